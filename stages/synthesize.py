"""DVC stage synthesize: render the embedded synthetic KITTI-format benchmark.

Reads params ``seed`` and ``synthesize`` and writes, atomically, the dataset folder ``synthesize.out``
(KITTI odometry layout plus depth, diagnostics ground truth, simulated ORB-SLAM2 keyframe trajectories
and manifest.json; see motionhint.synthetic.benchmark) and the preview figure ``synthesize.preview``.
Logs the frame counts, path lengths and rendering speed to MLflow.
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
    ap.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.config import load_params
    from motionhint.shared_params import shared_params
    from motionhint.synthetic.benchmark import render_benchmark, write_preview
    from motionhint.synthetic.params import synthesize_params
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    p = synthesize_params(params.get("synthesize"))
    seed = shared_params(params, "seed").seed
    with stage_run("synthesize", params={"seed": seed, "synthesize": p}, all_params=params) as tracker:
        manifest, timings = render_benchmark(p, seed, progress=lambda line: print(line, flush=True))
        write_preview(p.out, p.preview)
        seqs = manifest["sequences"]
        tracker.log_metrics({
            "frames_total": manifest["frames_total"],
            "sequences": len(seqs),
            "path_length_total_m": sum(s["path_length_m"] for s in seqs.values()),
            "render_fps": timings["render_fps"],
            "fps_with_writing": timings["fps"],
            "seconds": timings["total_s"],
            "orbslam2_maps": sum(s["orbslam2"]["maps"] for s in seqs.values()),
            "orbslam2_keyframes": sum(s["orbslam2"]["keyframes"] for s in seqs.values()),
        })
        tracker.log_metrics({f"path_length_m.{k}": v["path_length_m"] for k, v in seqs.items()})
        tracker.log_metrics({f"frames.{k}": v["frames"] for k, v in seqs.items()})
        tracker.log_artifact(Path(p.out) / "manifest.json", "synthesize")
        tracker.log_artifact(p.preview, "synthesize")
    print(f"wrote {p.out}: {len(seqs)} sequences, {manifest['frames_total']} frames at {p.height}x{p.width} "
          f"in {timings['total_s']:.1f} s (rendering {timings['render_fps']:.1f} frames/s; "
          f"{timings['fps']:.1f} frames/s with everything else); preview {p.preview}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main)
