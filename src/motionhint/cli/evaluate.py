"""``motionhint evaluate``: KITTI odometry metrics of one predicted trajectory against its ground truth.

Example::

    motionhint evaluate --gt data/synthetic/poses/09.txt --pred models/finetune/x/trajectories/09.txt \\
        --align 7dof --json metrics.json

Both files are KITTI pose files: 12 numbers a line (frame = line number), or 13 with a leading frame
index (frames may then be missing). Only frames present in both files are evaluated, as the
kitti-odom-eval toolbox does; a prediction covering fewer frames than the ground truth (a truncated SLAM
output) is still evaluated, with a warning on stderr saying how many of how many frames, and the JSON has
``n_frames`` (evaluated) beside ``n_frames_gt``. The summary goes
to stdout; ``--json`` writes the metrics atomically (``null`` where a metric has no data, e.g. no segment
of the requested lengths). Unreadable files exit with status 2 and the reader's message (file, line).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from motionhint.errors import FormatError, MotionHintError

FORMATS = ("auto", "kitti", "kitti-indexed")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from motionhint.evaluation.odometry import ALIGN_MODES, DEFAULT_SEGMENT_LENGTHS

    parser.add_argument("--gt", required=True, metavar="FILE", help="ground-truth poses (KITTI format)")
    parser.add_argument("--pred", required=True, metavar="FILE", help="predicted poses (KITTI format)")
    parser.add_argument("--align", choices=ALIGN_MODES, default="7dof",
                        help="alignment of the prediction onto the ground truth: 7dof (Umeyama with scale, "
                             "default), 6dof (without scale), scale (least-squares scale only), none")
    parser.add_argument("--json", metavar="OUT", help="also write the metrics to this JSON file")
    parser.add_argument("--lengths", type=float, nargs="+", metavar="M",
                        default=list(DEFAULT_SEGMENT_LENGTHS),
                        help="segment lengths in metres (default: 100 200 ... 800)")
    parser.add_argument("--step-size", type=int, default=10, metavar="N",
                        help="stride of segment start frames (default: 10)")
    parser.add_argument("--gt-format", choices=FORMATS, default="auto", help="format of --gt (default: detect)")
    parser.add_argument("--pred-format", choices=FORMATS, default="auto",
                        help="format of --pred (default: detect)")


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return "n/a"
    return f"{v:.{digits}f}"


def format_summary(summary: dict[str, Any]) -> str:
    """A readable multi-line summary of :meth:`OdometryResult.summary`."""
    lines = [
        f"frames evaluated       {summary['n_frames']} of {summary['n_frames_gt']}",
        f"alignment              {summary['align']} (scale {summary['scale']:.6g})",
        f"segments               {summary['n_segments']}",
        f"t_err (%)              {_fmt(summary['t_err_pct'])}",
        f"r_err (deg/100 m)      {_fmt(summary['r_err_deg_per_100m'])}",
        f"ATE (m)                {_fmt(summary['ate_m'])}",
        f"RPE (m)                {_fmt(summary['rpe_m'])}",
        f"RPE (deg)              {_fmt(summary['rpe_deg'])}",
        "per length:   length    t_err (%)   r_err (deg/100 m)   segments",
    ]
    for key, v in summary["per_length"].items():
        lines.append(f"              {key:>6}   {_fmt(v['t_err_pct']):>10}   {_fmt(v['r_err_deg_per_100m']):>17}"
                     f"   {v['n_segments']:>8}")
    if summary["n_segments"] == 0:
        lines.append("note: the trajectory is shorter than every segment length: t_err and r_err are undefined")
    return "\n".join(lines)


def _read(path: str, fmt: str, what: str):
    from motionhint.trajectory import read_trajectory

    traj = read_trajectory(path, fmt)
    if traj.frames is None:
        raise FormatError(f"{what} has timestamps but no frame indices; give a KITTI file "
                          "(12 numbers a line, or 13 with a leading frame index)", path)
    return traj


def run(args: argparse.Namespace) -> int:
    from motionhint.evaluation.odometry import evaluate_odometry
    from motionhint.fileio import write_json

    if args.step_size < 1:
        raise MotionHintError(f"--step-size must be >= 1, got {args.step_size}")
    if any(not (L > 0 and math.isfinite(L)) for L in args.lengths):
        raise MotionHintError("--lengths must be finite numbers > 0")
    if len(set(args.lengths)) != len(args.lengths):
        raise MotionHintError("--lengths must be distinct")
    gt = _read(args.gt, args.gt_format, "the ground truth")
    pred = _read(args.pred, args.pred_format, "the prediction")
    try:
        result = evaluate_odometry(gt, pred, args.align, args.lengths, args.step_size)
    except MotionHintError as e:
        raise MotionHintError(f"cannot evaluate {args.pred} against {args.gt}: {e}") from None
    summary = result.summary()
    summary["gt"] = str(args.gt)
    summary["pred"] = str(args.pred)
    if result.partial:
        print(f"warning: {args.pred}: {result.coverage_note()}", file=sys.stderr)
    print(format_summary(summary))
    if args.json:
        write_json(args.json, summary)
        print(f"wrote {args.json}")
    return 0
