"""DVC stage import_trajectories@<source>: SLAM outputs -> per-frame, segmented, quality-gated trajectories.

Reads params ``trajectories`` (the named source, ``import`` and ``quality``), imports every listed sequence
(running the source's SLAM first where it names one: an executable, or the orbslam3 engine of
motionhint.slam, whose files go to ``<out>/<source>/raw/NN/``) and writes ``<out>/<source>/`` atomically:
``NN.txt`` (frame index + 3x4, every frame of the kept segments) for kept sequences, ``segments.json`` and
``report.json`` (figures, errors, kept / dropped with the reason for every sequence). Logs to MLflow.

Your own SLAM trajectories: README.md, section 'Use your own SLAM trajectories'.
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
from pathlib import Path

from motionhint.stage import stage_main, stage_process


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", required=True, help="source name under params trajectories.sources")
    ap.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.config import load_params
    from motionhint.errors import MotionHintError
    from motionhint.importer.files import import_source, source_metrics
    from motionhint.importer.params import trajectories_params
    from motionhint.tracking.runs import stage_run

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
    if src.run is not None and src.run.engine == "orbslam3":
        section["orbslam3"] = tp.as_dict()["orbslam3"]
    with stage_run("import_trajectories", params=section, tags={"source": args.source},
                   all_params=params) as tracker:
        report = import_source(tp, args.source)
        tracker.log_metrics(source_metrics(report))
        if report["dropped"]:
            tracker.log_params({"dropped": report["dropped"]})
            tracker.set_tags({"motionhint.dropped": ", ".join(sorted(report["dropped"]))})
        tracker.log_artifact(Path(tp.out) / args.source / "report.json", "import_trajectories")
        tracker.log_artifact(Path(tp.out) / args.source / "segments.json", "import_trajectories")
    print(f"{args.source}: kept {len(report['kept'])} of {len(src.sequences)} sequences "
          f"({', '.join(report['kept']) or 'none'}); wrote {Path(tp.out) / args.source}")
    return 0


def _hint() -> str:
    from motionhint.importer.files import README_SECTION

    return f"(how to point a source at your own SLAM trajectories: {README_SECTION})"


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv), hint=_hint)


if __name__ == "__main__":
    stage_process(main, short=True)
