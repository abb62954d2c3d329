"""``motionhint profile NAME``: write params.yaml with a profile merged over it (motionhint.profiles)."""

from __future__ import annotations

import argparse
from pathlib import Path

from motionhint.errors import ParamsError
from motionhint.profiles import apply_profile


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", help="profile name: smoke, paper, default, or a folder under profiles/")
    p.add_argument("--params", default="params.yaml", help="params file to start from (default params.yaml)")
    p.add_argument("--out", default=None, help="where to write (default: overwrite --params)")


def run(args: argparse.Namespace) -> int:
    params = Path(args.params)
    root = params.resolve().parent
    if not params.exists():
        raise ParamsError("params file not found", params)
    files = apply_profile(root, args.name, params, Path(args.out or params))
    print(f"wrote {args.out or params} with profile '{args.name}'"
          + (f" ({', '.join(str(f.relative_to(root)) for f in files)})" if files else ""))
    return 0
