"""DVC stage import_trajectories@<source>: SLAM outputs -> per-frame, segmented, quality-gated trajectories.

Reads params ``trajectories`` (the named source, ``import`` and ``quality``), imports every listed sequence
(running the SLAM executable first where the source names one) and writes ``<out>/<source>/`` atomically:
``NN.txt`` (frame index + 3x4, every frame of the kept segments) for kept sequences, ``segments.json`` and
``report.json`` (figures, errors, kept / dropped with the reason for every sequence). Logs to MLflow.

Your own SLAM trajectories: README.md, section 'Use your own SLAM trajectories'.
"""

from __future__ import annotations

try:                                     # the interpreter that DVC ran must be the project's environment
    import motionhint  # noqa: F401
except ModuleNotFoundError:
    raise SystemExit(f"error: {__import__('sys').executable} cannot import motionhint: activate the project's "
                     "environment first (`. .venv/bin/activate`, see README.md), then `dvc checkout` restores the "
                     "outputs DVC removed before running this stage") from None

import argparse
import gc
import sys
from pathlib import Path

from motionhint.config import load_params
from motionhint.errors import MotionHintError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", required=True, help="source name under params trajectories.sources")
    ap.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    args = ap.parse_args(argv)
    try:
        from motionhint.importer import trajectories_params
        from motionhint.importer_io import import_source, source_metrics
        from motionhint.tracking import stage_run

        params = load_params(args.params)
        if "trajectories" not in params:
            raise MotionHintError("missing section 'trajectories'", args.params)
        section = params["trajectories"]
        sources = section.get("sources") if isinstance(section, dict) else None
        if isinstance(sources, dict) and args.source in sources:
            # only this source's settings: another source's keys are no input of this stage (dvc.yaml declares
            # trajectories.sources.<this source>), so they are neither validated nor read here
            section = {**section, "sources": {args.source: sources[args.source]}}
        tp = trajectories_params(section)
        src = tp.source(args.source)
        section = {"out": tp.out, "source": tp.as_dict()["sources"][args.source],
                   "import": tp.as_dict()["import"], "quality": tp.as_dict()["quality"]}
        with stage_run("import_trajectories", params=section, tags={"source": args.source},
                       all_params=params) as run:
            report = import_source(tp, args.source)
            run.log_metrics(source_metrics(report))
            if report["dropped"]:
                run.log_params({"dropped": report["dropped"]})
                run.set_tags({"motionhint.dropped": ", ".join(sorted(report["dropped"]))})
            run.log_artifact(Path(tp.out) / args.source / "report.json", "import_trajectories")
            run.log_artifact(Path(tp.out) / args.source / "segments.json", "import_trajectories")
        print(f"{args.source}: kept {len(report['kept'])} of {len(src.sequences)} sequences "
              f"({', '.join(report['kept']) or 'none'}); wrote {Path(tp.out) / args.source}")
    except MotionHintError as e:
        from motionhint.importer_io import README_SECTION

        print(f"error: {e}", file=sys.stderr)
        print(f"(how to point a source at your own SLAM trajectories: {README_SECTION})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    gc.disable()      # a short process: see stages/report.py
    rc = main()
    gc.freeze()
    raise SystemExit(rc)
