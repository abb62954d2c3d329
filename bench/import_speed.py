"""Speed of trajectory import on a 4541-frame sequence (KITTI 00's length).

Measured, each as the median of ``--repeat`` runs (seconds):

* ``kitti_per_frame_s``: ``import_file`` of ORB-SLAM2's stereo output on KITTI 00 (4541 lines of 12 numbers):
  reading, association, segmentation, interpolation (nothing to fill: every frame is a pose);
* ``tum_keyframes_s``: ``import_file`` of the same trajectory as TUM keyframes (every ``--every``-th frame,
  7 decimals) with KITTI 00's times.txt: timestamp association, segmentation, slerp/lerp onto every frame;
* ``segment_and_interpolate_s``: the pure part alone (:func:`motionhint.importer.segments.import_poses`) on those keyframes;
* ``errors_s``: the report's per-segment 7-DoF t_err / r_err / ATE against the ground truth;
* the interpolation error of the TUM keyframes against the per-frame original (max / RMS metres, max degrees).

Data: ``../shared/data`` when present (KITTI 00 ground truth, times and ORB-SLAM2 stereo output); otherwise a
synthetic drive of the same length, with a note in the JSON.

Usage: ``python bench/import_speed.py [--repeat N] [--every K]``; prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from motionhint import geometry as g
from motionhint.importer.files import import_file, segment_errors
from motionhint.importer.params import ImportParams, QualityParams
from motionhint.importer.segments import import_poses
from motionhint.kitti import read_times
from motionhint.trajectory import Trajectory, read_trajectory, write_trajectory

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
N_FRAMES = 4541


def synthetic_drive(n: int) -> np.ndarray:
    k = np.arange(n - 1)
    v = np.zeros((n - 1, 6))
    v[:, 2] = 0.85 * (1.0 + 0.3 * np.sin(k / 60.0))
    v[:, 4] = 0.01 * np.sin(k / 90.0)
    return g.relative_to_absolute(g.vec_to_se3(v))


def timed(fn, repeat: int) -> tuple[float, object]:
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--every", type=int, default=5, help="keyframe stride of the TUM conversion (default 5)")
    args = ap.parse_args()
    params, q = ImportParams(), QualityParams()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        orb = SHARED_DATA / "orbslam2" / "KITTI_00_ORB_stereo.txt"
        if orb.is_file():
            data = "KITTI 00: ORB-SLAM2 stereo output, times.txt and ground truth from ../shared/data"
            per_frame_path = orb
            times = read_times(SHARED_DATA / "kitti_odometry" / "times_00.txt")
            gt = read_trajectory(SHARED_DATA / "kitti_odometry" / "poses" / "00.txt", "kitti")
        else:
            data = "synthetic drive of 4541 frames (../shared/data not found)"
            per_frame_path = tmp / "per_frame.txt"
            gt = Trajectory(synthetic_drive(N_FRAMES))
            write_trajectory(per_frame_path, gt, "kitti")
            times = 0.1036 * np.arange(N_FRAMES)
        per_frame = read_trajectory(per_frame_path, "kitti")

        idx = np.arange(0, len(per_frame), args.every)
        if idx[-1] != len(per_frame) - 1:
            idx = np.append(idx, len(per_frame) - 1)
        tum = tmp / "KeyFrameTrajectory.txt"
        quat = g.matrix_to_quat(per_frame.poses[idx, :3, :3])
        with open(tum, "w") as fh:
            for j, k in enumerate(idx):
                fh.write(" ".join(f"{x:.7f}" for x in [times[k], *per_frame.poses[k, :3, 3], *quat[j]]) + "\n")

        import_file(per_frame_path, "kitti", times, params, q.min_segment_frames)       # warm-up
        t_kitti, fi_k = timed(lambda: import_file(per_frame_path, "kitti", times, params, q.min_segment_frames),
                              args.repeat)
        t_tum, fi_t = timed(lambda: import_file(tum, "tum", times, params, q.min_segment_frames), args.repeat)
        kf = fi_t.keyframes
        t_pure, res = timed(lambda: import_poses(kf.frames, kf.poses, kf.n_frames, params,
                                                          q.min_segment_frames, times), args.repeat)
        segment_errors(fi_k.result, gt, q)                                               # warm-up (imports)
        t_err, errs = timed(lambda: segment_errors(fi_t.result, gt, q), args.repeat)

    d = np.linalg.norm(res.poses[:, :3, 3] - per_frame.poses[res.frames, :3, 3], axis=1)
    ang = np.degrees(g.rotation_angle(np.swapaxes(res.poses[:, :3, :3], 1, 2) @ per_frame.poses[res.frames, :3, :3]))
    print(json.dumps({
        "data": data,
        "frames": int(len(per_frame)),
        "keyframe_stride": args.every,
        "keyframes": int(len(kf.frames)),
        "frames_covered": int(res.frames_covered),
        "segments": [[int(a), int(b)] for a, b in res.segments],
        "kitti_per_frame_s": round(t_kitti, 5),
        "tum_keyframes_s": round(t_tum, 5),
        "segment_and_interpolate_s": round(t_pure, 5),
        "errors_s": round(t_err, 5),
        "interp_err_max_m": round(float(d.max()), 5),
        "interp_err_rms_m": round(float(np.sqrt(np.mean(d ** 2))), 5),
        "interp_err_max_deg": round(float(ang.max()), 5),
        "median_step_m": round(float(res.median_step), 5),
        "t_err_pct_tum_keyframes": None if errs["t_err_pct"] is None else round(errs["t_err_pct"], 5),
        "repeat": args.repeat,
    }))


if __name__ == "__main__":
    main()
