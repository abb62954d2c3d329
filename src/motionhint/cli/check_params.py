"""``motionhint check-params [--params FILE] [--profile P]``: validate every section of a profile's params
(motionhint.check_params)."""

from __future__ import annotations

import argparse
from pathlib import Path

from motionhint.check_params import check_params, resolved_params
from motionhint.errors import ParamsError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    p.add_argument("--profile", default=None,
                   help="merge this profile over it first (smoke, paper, study, default, or a folder under profiles/)")


def run(args: argparse.Namespace) -> int:
    path = Path(args.params)
    params, files = resolved_params(path, args.profile)
    shown = f"{path}" + (f" with profile '{args.profile}'" if args.profile else "")
    try:
        sections = check_params(params)
    except ParamsError as e:
        if not files:
            raise
        merged = ", ".join(str(f.relative_to(path.resolve().parent)) for f in files)
        raise ParamsError(f"{e.reason} (profile '{args.profile}': {merged} merged over it)", e.path, e.line) \
            from None
    print(f"{shown}: valid ({len(sections)} sections: {', '.join(sections)})")
    return 0
