"""Profiles: partial params files merged over params.yaml.

``profiles/<name>/*.yaml`` (one file per params section, merged in name order) or ``profiles/<name>.yaml``.
- ``smoke``: tiny images, few sequences' frames and steps: the whole DAG in about 8 minutes (CI).
- ``paper``: the paper's scale (real KITTI at 640x192, 20 epochs; set ``dataset.root`` to your download).
- ``study``: five fine-tuning seeds per row (``finetune.seeds``), 3x longer fine-tunes, 2x pre-training: the
  paired verdicts over seeds (reports/verdict.md).
- ``default``: params.yaml as committed (``git checkout params.yaml`` restores it).

``motionhint profile smoke`` (motionhint.cli.profile) rewrites params.yaml in place; ``--out FILE`` writes elsewhere.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from motionhint.errors import ParamsError
from motionhint.fileio import atomic_open


def profile_files(root: Path, name: str) -> list[Path]:
    folder = root / "profiles" / name
    single = root / "profiles" / f"{name}.yaml"
    files = sorted(folder.glob("*.yaml")) if folder.is_dir() else []
    if single.exists():
        files.append(single)
    if not files and name != "default":
        known = sorted({p.stem for p in (root / "profiles").glob("*")} | {"default"})
        raise ParamsError(f"unknown profile '{name}' (known: {', '.join(known)})", root / "profiles")
    return files


def deep_merge(base: Any, over: Any) -> Any:
    """Merge mapping ``over`` into ``base`` in place (mappings recursively; anything else replaced)."""
    if isinstance(base, dict) and isinstance(over, dict):
        for k, v in over.items():
            if k in base and isinstance(base[k], dict) and isinstance(v, dict):
                deep_merge(base[k], v)
            else:
                base[k] = v
        return base
    return over


def apply_profile(root: Path, name: str, params_path: Path, out: Path) -> list[Path]:
    from ruamel.yaml import YAML

    yaml = YAML()
    yaml.preserve_quotes = True
    yaml.width = 120
    data = yaml.load(params_path.read_text(encoding="utf-8"))
    files = profile_files(root, name)
    for f in files:
        over = yaml.load(f.read_text(encoding="utf-8"))
        if over is None:
            continue
        if not isinstance(over, dict):
            raise ParamsError("a profile file must be a mapping", f)
        deep_merge(data, over)
    buf = io.StringIO()
    yaml.dump(data, buf)
    with atomic_open(out, "w", encoding="utf-8") as fh:
        fh.write(buf.getvalue())
    return files
