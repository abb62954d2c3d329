"""The ``motionhint`` command (also ``python -m motionhint``).

Subcommands are registered in :data:`COMMANDS` as ``name -> (module, help)``; the modules of this package
(``synthesize``, ``import_trajectories``, ``evaluate``, ``tracking``, ``profile``,
``check_params``, ``repro``) hold argument parsing only and call the library. A module
provides ``add_arguments(parser)`` and ``run(args) -> int``; it is imported only when its subcommand runs, so
``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from motionhint import __version__
from motionhint.errors import MotionHintError

COMMANDS: dict[str, tuple[str, str]] = {
    "synthesize": ("motionhint.cli.synthesize", "render the embedded synthetic KITTI-format benchmark"),
    "import-trajectories": ("motionhint.cli.import_trajectories",
                            "convert a SLAM trajectory file to a per-frame KITTI file"),
    "evaluate": ("motionhint.cli.evaluate", "KITTI odometry metrics (t_err, r_err, ATE, RPE) of a trajectory"),
    "tracking-init": ("motionhint.cli.tracking", "create or upgrade the MLflow tracking store once"),
    "ui": ("motionhint.cli.tracking", "open the MLflow UI on the project's store (127.0.0.1)"),
    "profile": ("motionhint.cli.profile", "write params.yaml for a profile (default, smoke, paper)"),
    "check-params": ("motionhint.cli.check_params", "validate every params section of a profile, as the stages parse them"),
    "repro": ("motionhint.cli.repro", "`dvc repro` with up to N independent stages at once"),
}


def _build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = argparse.ArgumentParser(
        prog="motionhint",
        description="MotionHint reproducibility pipeline: synthetic KITTI benchmark, trajectory import, "
                    "PPnet, MonoDepth2/SC-Depth, MotionHint fine-tuning, KITTI evaluation and the paper's tables. "
                    "The whole pipeline runs with `dvc repro`; these commands are its parts for use outside DVC.",
    )
    parser.add_argument("--version", action="version", version=f"motionhint {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser, sub


def main(argv: list[str] | None = None) -> int:
    from motionhint import logs

    logs.configure()        # the library's INFO and warnings on stderr, message only
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, sub = _build_parser()
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            adder = getattr(module, f"add_arguments_{name.replace('-', '_')}", None) or module.add_arguments
            adder(p)
            p.set_defaults(_module=module, _name=name)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    runner = getattr(args._module, f"run_{args._name.replace('-', '_')}", None) or args._module.run
    try:
        return int(runner(args) or 0)
    except MotionHintError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
