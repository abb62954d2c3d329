"""``motionhint import-trajectories``: one SLAM trajectory file to a per-frame KITTI file.

Argument parsing only; the reading, import and report are :mod:`motionhint.importer.files`.
"""

from __future__ import annotations

import argparse
import sys

from motionhint.errors import FormatError, MotionHintError
from motionhint.fileio import write_json
from motionhint.importer.files import README_SECTION, errors_text, import_file, segment_errors
from motionhint.importer.params import FORMATS
from motionhint.importer.params import ImportParams, QualityParams
from motionhint.trajectory import read_trajectory, write_trajectory


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d_imp, d_q = ImportParams(), QualityParams()
    parser.epilog = (f"To train the pipeline's PPnets on your own SLAM runs (a folder of KeyFrameTrajectory.txt, a "
                     f"KITTI file per sequence, or a SLAM executable), see {README_SECTION}.")
    parser.add_argument("--input", required=True, help="the trajectory file (e.g. KeyFrameTrajectory.txt)")
    parser.add_argument("--format", default="auto", choices=FORMATS,
                        help="input format (default: auto, from the first data line)")
    parser.add_argument("--times", help="the sequence's times.txt: needed for tum / euroc-ns timestamps; for kitti "
                                        "formats it fixes the number of frames")
    parser.add_argument("--out", required=True, help="output file: frame index + 3x4 pose a line, every covered frame")
    parser.add_argument("--report", help="write the figures (coverage, segments, breaks, errors) to this JSON file")
    parser.add_argument("--gt", help="ground-truth poses (kitti format) of the sequence: adds per-segment 7-DoF "
                                     "t_err / r_err / ATE to the report")
    parser.add_argument("--stamp-tolerance", type=float, default=d_imp.stamp_tolerance_s, metavar="S",
                        help=f"seconds between a timestamp and its frame (default {d_imp.stamp_tolerance_s})")
    parser.add_argument("--max-gap-frames", type=int, default=d_imp.max_gap_frames, metavar="N",
                        help=f"split where poses are more than N frames apart (default {d_imp.max_gap_frames})")
    parser.add_argument("--min-segment-frames", type=int, default=d_q.min_segment_frames, metavar="N",
                        help=f"drop segments shorter than N frames (default {d_q.min_segment_frames})")


def run(args: argparse.Namespace) -> int:
    from motionhint.config import from_dict
    from motionhint.kitti import read_times

    from motionhint.errors import ParamsError

    try:
        imp = from_dict(ImportParams, {"stamp_tolerance_s": args.stamp_tolerance,
                                       "max_gap_frames": args.max_gap_frames}, "option")
        quality = from_dict(QualityParams, {"min_segment_frames": args.min_segment_frames}, "option")
    except ParamsError as e:
        msg = e.reason
        for key, opt in (("option.stamp_tolerance_s", "--stamp-tolerance"), ("option.max_gap_frames", "--max-gap-frames"),
                         ("option.min_segment_frames", "--min-segment-frames")):
            msg = msg.replace(key, opt)
        raise MotionHintError(msg) from None
    frame_times = read_times(args.times) if args.times else None
    fi = import_file(args.input, args.format, frame_times, imp, quality.min_segment_frames, args.times)
    if not fi.result.segments:
        longest = max((d["frames"][1] - d["frames"][0] + 1 for d in fi.report["dropped_segments"]), default=0)
        raise FormatError(f"no segment of at least {quality.min_segment_frames} frames (longest: {longest} frames; "
                          f"{len(fi.report['dropped_segments'])} segment(s) dropped): nothing written", args.input)
    report = fi.report
    if args.gt:
        gt = read_trajectory(args.gt, "kitti")
        errs = segment_errors(fi.result, gt, quality)
        errs["ground_truth"] = "ground_truth"
        errs["ground_truth_file"] = str(args.gt)
        report["errors"] = errs
    write_trajectory(args.out, fi.trajectory(), "kitti-indexed")
    if args.report:
        write_json(args.report, report)
    print(f"{args.input}: {report['frames_covered']}/{report['frames']} frames ({report['coverage']:.1%}) in "
          f"{len(report['segments'])} segment(s), {report['keyframes']} poses matched, "
          f"{report['unmatched_stamps']} unmatched; wrote {args.out}" + errors_text(report.get("errors")),
          file=sys.stdout)
    return 0
