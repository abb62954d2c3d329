"""``python -m motionhint.repro.dvc_command ARGS``: DVC's command line (``python -m dvc ARGS``) with dvc.lock read faster.

After every stage DVC rewrites the whole dvc.lock: it reads the file with ruamel.yaml's round-trip loader (pure
Python; it keeps comments and layout so that a hand-written YAML file survives an update), updates the stage's
entry and dumps the file again. dvc.lock is written only by DVC and carries no comments, and DVC's dumper writes
the same bytes whether it is handed the round-trip loader's mappings or plain ones (DVC's own floats, ints,
strings and lists read back to what DVC wrote; tests/test_dvc_cli.py checks that on a lock with every kind of
value DVC records). With the lock of this project's 50 stages (~7,000 lines) the round-trip load is ~2
CPU-s of every ``dvc repro --single-item`` on a slow 2-core machine, the safe (C) load ~0.4.

Here, and only for files named ``dvc.lock``, DVC's ``parse_yaml_for_update`` reads with its safe loader; every
other file (dvc.yaml, params files) keeps the round-trip loader. ``motionhint repro`` runs its stages' DVC
processes through this module; plain ``dvc`` is unchanged and both write the same dvc.lock.
"""

from __future__ import annotations

import os
import sys
from typing import Any

LOCK_NAME = "dvc.lock"


def install() -> None:
    """Make DVC read ``dvc.lock`` for an update with its safe loader (idempotent)."""
    from dvc.utils.serialize import _yaml

    if getattr(_yaml.parse_yaml_for_update, "_motionhint_lock_loader", False):
        return
    round_trip = _yaml.parse_yaml_for_update

    def parse_yaml_for_update(text: str, path: Any) -> Any:
        """DVC's loader for files it rewrites, but safe (C) mappings for dvc.lock, round-trip for the rest."""
        if os.path.basename(os.fspath(path)) == LOCK_NAME:
            return _yaml.parse_yaml(text, path)
        return round_trip(text, path)

    parse_yaml_for_update._motionhint_lock_loader = True          # type: ignore[attr-defined]
    _yaml.parse_yaml_for_update = parse_yaml_for_update


def main(argv: list[str] | None = None) -> int:
    install()
    from dvc.cli import main as dvc_main

    return dvc_main(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
