"""``motionhint synthesize``: render the embedded synthetic benchmark outside DVC.

Defaults come from the ``synthesize:`` section (and the top-level ``seed``) of ``params.yaml`` in the
current folder when there is one, else from the built-in defaults; the options override them.
``--motion-stats POSES_DIR`` renders nothing: it drives every sequence and prints the motion statistics
of the drives (motionhint.synthetic.motion_stats) beside those of the KITTI ground truth 00-10 in
POSES_DIR, as a table and as one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from motionhint.config import DEFAULT_PARAMS, load_params
from motionhint.errors import ParamsError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, help="output folder (default: synthesize.out)")
    p.add_argument("--sequences", type=int, default=None, help="number of sequences, 00..N-1 (at most 22)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per sequence (default: KITTI's counts times synthesize.frame_scale)")
    p.add_argument("--height", type=int, default=None, help="image height in pixels")
    p.add_argument("--width", type=int, default=None, help="image width in pixels")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: params.yaml seed, else 0)")
    p.add_argument("--stereo", action="store_true", default=None, help="also render the right camera (image_3)")
    p.add_argument("--params", default=DEFAULT_PARAMS, help="params file to read when it exists (default params.yaml)")
    p.add_argument("--preview", default=None, help="also write the preview figure to this PNG")
    p.add_argument("--motion-stats", default=None, metavar="POSES_DIR",
                   help="render nothing: print the drives' motion statistics beside those of the KITTI poses "
                        "00.txt..10.txt in POSES_DIR")


def resolve(args: argparse.Namespace) -> tuple[Any, int]:
    """The validated params and the seed for ``args`` (params.yaml values overridden by the options)."""
    from motionhint.synthetic.params import synthesize_params

    params: dict[str, Any] = {}
    if args.params and Path(args.params).exists():
        params = load_params(args.params)
    raw = params.get("synthesize") or {}
    if not isinstance(raw, dict):
        raise ParamsError(f"synthesize: expected a mapping, got {raw!r}", args.params)
    section = dict(raw)
    for key in ("out", "sequences", "frames", "height", "width", "stereo"):
        v = getattr(args, key)
        if v is not None:
            section[key] = v
    p = synthesize_params(section)
    seed = args.seed if args.seed is not None else params.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ParamsError(f"seed: expected a non-negative integer, got {seed!r}", args.params)
    return p, int(seed)


def motion_stats(p: Any, seed: int, poses_dir: str) -> int:
    import json

    from motionhint.errors import MotionHintError
    from motionhint.synthetic.benchmark import plan_sequence, sequence_plans
    from motionhint.synthetic.motion import kitti_poses
    from motionhint.synthetic.motion_stats import STAT_KEYS, motion_statistics
    from motionhint.trajectory import read_trajectory

    files = [Path(poses_dir) / f"{i:02d}.txt" for i in range(11)]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise MotionHintError(f"KITTI ground truth not found: {', '.join(missing)}")
    kitti = motion_statistics([read_trajectory(f, "kitti").poses for f in files])
    drives = [plan_sequence(plan, p, seed)[1] for plan in sequence_plans(p)]
    synth = motion_statistics([kitti_poses(d.cam_to_map) for d in drives])
    print(f"{'statistic':<15s}{'synthetic':>11s}{'KITTI':>11s}{'ratio':>8s}")
    for k in STAT_KEYS:
        print(f"{k:<15s}{synth[k]:11.4f}{kitti[k]:11.4f}{synth[k] / kitti[k]:8.2f}")
    frames = sum(len(d) for d in drives)
    print(json.dumps({"synthetic": {k: round(synth[k], 6) for k in STAT_KEYS},
                      "kitti": {k: round(kitti[k], 6) for k in STAT_KEYS},
                      "synthetic_frames": frames, "kitti_frames": kitti["pairs"] + len(files), "seed": seed}))
    return 0


def run(args: argparse.Namespace) -> int:
    from motionhint.synthetic.benchmark import render_benchmark, write_preview

    p, seed = resolve(args)
    if args.motion_stats:
        return motion_stats(p, seed, args.motion_stats)
    manifest, timings = render_benchmark(p, seed, progress=lambda line: print(line, flush=True))
    if args.preview:
        write_preview(p.out, args.preview)
    print(f"wrote {p.out}: {len(manifest['sequences'])} sequences, {manifest['frames_total']} frames "
          f"({p.height}x{p.width}) in {timings['total_s']:.1f} s; rendering {timings['render_fps']:.1f} frames/s, "
          f"{timings['fps']:.1f} frames/s with PNG writing, world building and ORB-SLAM2 simulation",
          file=sys.stdout)
    return 0
