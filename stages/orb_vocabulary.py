"""DVC stage orb_vocabulary: a DBoW2 vocabulary of ORB descriptors for the orbslam3 engine.

Reads params ``trajectories.orbslam3`` and writes ``trajectories.orbslam3.vocabulary_dir`` atomically:
``ORBvoc.txt`` (ORB-SLAM's text format) built from every ``build.frame_step``-th frame of the training
sequences ``build.sequences`` (never 09 or 10), and ``vocabulary.json`` (what was built, its sha256 and the
build time). Builds nothing (vocabulary.json says why) where ``trajectories.orbslam3.vocabulary`` names the
official ORBvoc.txt or ``build.sequences`` is empty (the smoke profile, whose sources are simulated).
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse

from motionhint.stage import stage_main, stage_process


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.config import from_dict, load_params
    from motionhint.errors import MotionHintError
    from motionhint.slam.params import Orbslam3Params
    from motionhint.slam.vocabulary_io import build_from_dataset
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    section = params.get("trajectories")
    if not isinstance(section, dict):
        raise MotionHintError("missing section 'trajectories'", args.params)
    p = from_dict(Orbslam3Params, section.get("orbslam3"), "trajectories.orbslam3")
    with stage_run("orb_vocabulary", params={"orbslam3": p}, all_params=params) as tracker:
        info = build_from_dataset(p)
        tracker.log_metrics({k: info[k] for k in ("descriptors", "images", "nodes", "words", "extract_seconds",
                                                  "build_seconds") if k in info})
        tracker.set_tags({"motionhint.vocabulary_built": str(info["built"]).lower()})
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main, short=True)
