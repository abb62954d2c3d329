"""Speed of the vectorised KITTI segment errors against a straightforward Python loop.

The baseline, :func:`segment_errors_loop`, computes the same numbers the way the kitti-odom-eval
toolbox does: for every start frame (stride ``step_size``) and every length, walk forward frame by frame
until the ground-truth path distance exceeds ``dist[start] + length``, then invert and multiply the 4x4
poses of that one segment. :func:`motionhint.evaluation.odometry.segment_errors` finds all segment ends with one
``searchsorted`` and evaluates all segments with batched products. Both run side by side on the same
aligned poses; the results must agree.

Data: KITTI 00 ground truth and ORB-SLAM2 stereo output from ``../shared/data`` when present; otherwise
a synthetic trajectory of the same length (4541 frames, about 3.7 km), with a note in the JSON.

Usage: ``python bench/eval_speed.py [--repeat N]``; prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
KITTI00_FRAMES = 4541


def segment_errors_loop(gt_poses: np.ndarray, pred_poses: np.ndarray, valid: np.ndarray | None = None,
                        lengths=(100, 200, 300, 400, 500, 600, 700, 800), step_size: int = 10) -> dict[str, list]:
    """Segment errors with one Python iteration per (start frame, length): the toolbox's way.

    Same inputs and semantics as :func:`motionhint.evaluation.odometry.segment_errors`; returns plain lists
    ``first, last, length, t_err, r_err`` in the same order (start-major, then length).
    """
    n = len(gt_poses)
    valid = [True] * n if valid is None else [bool(v) for v in valid]
    dist = [0.0]
    for i in range(n - 1):
        dx = gt_poses[i][0, 3] - gt_poses[i + 1][0, 3]
        dy = gt_poses[i][1, 3] - gt_poses[i + 1][1, 3]
        dz = gt_poses[i][2, 3] - gt_poses[i + 1][2, 3]
        dist.append(dist[i] + np.sqrt(dx ** 2 + dy ** 2 + dz ** 2))
    out: dict[str, list] = {"first": [], "last": [], "length": [], "t_err": [], "r_err": []}
    for first in range(0, n, step_size):
        for length in lengths:
            last = -1
            for i in range(first, n):
                if dist[i] > dist[first] + length:
                    last = i
                    break
            if last == -1 or not valid[first] or not valid[last]:
                continue
            delta_gt = np.dot(np.linalg.inv(gt_poses[first]), gt_poses[last])
            delta_pred = np.dot(np.linalg.inv(pred_poses[first]), pred_poses[last])
            E = np.dot(np.linalg.inv(delta_pred), delta_gt)
            d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            r = np.arccos(max(min(d, 1.0), -1.0))
            t = np.sqrt(E[0, 3] ** 2 + E[1, 3] ** 2 + E[2, 3] ** 2)
            out["first"].append(first)
            out["last"].append(last)
            out["length"].append(float(length))
            out["t_err"].append(t / length)
            out["r_err"].append(r / length)
    return out


def _synthetic(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI-like drive (about 0.8 m a frame, slow turns) and a drifting, noisy estimate of it."""
    from motionhint import geometry

    rng = np.random.default_rng(seed)
    v = np.zeros((n - 1, 6))
    v[:, 2] = 0.8 + 0.1 * rng.standard_normal(n - 1)
    v[:, 4] = 0.01 * np.sin(np.arange(n - 1) / 150.0) + 0.002 * rng.standard_normal(n - 1)
    gt = geometry.relative_to_absolute(geometry.vec_to_se3(v))
    noise = np.zeros_like(v)
    noise[:, :3] = 0.01 * rng.standard_normal((n - 1, 3))
    noise[:, 3:] = 0.0005 * rng.standard_normal((n - 1, 3))
    est = geometry.relative_to_absolute(geometry.vec_to_se3(v + noise))
    return gt, est


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _interleaved(loop_fn, vec_fn, repeat: int, inner: int = 10) -> tuple[float, float]:
    """Best times of both, measured alternately (so that load from other processes hits both alike)."""
    t_loop, t_vec = [], []
    for _ in range(repeat):
        t_loop.append(_timed(loop_fn))
        t_vec.extend(_timed(vec_fn) for _ in range(inner))
    return min(t_loop), min(t_vec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs of the loop baseline (best is kept); "
                    "the vectorised version runs 10x as often, interleaved")
    args = ap.parse_args(argv)

    from motionhint.evaluation import odometry as ev

    gt_file = SHARED_DATA / "kitti_odometry" / "poses" / "00.txt"
    pred_file = SHARED_DATA / "orbslam2" / "KITTI_00_ORB_stereo.txt"
    result: dict = {}
    if gt_file.is_file() and pred_file.is_file():
        from motionhint.trajectory import read_trajectory

        gt, pred = read_trajectory(gt_file, "kitti"), read_trajectory(pred_file, "kitti")
        result["data"] = "KITTI 00: ground truth vs ORB-SLAM2 stereo (../shared/data)"
    else:
        gt, pred = _synthetic(KITTI00_FRAMES)
        result["data"] = "synthetic"
        result["note"] = (f"../shared/data not found at {SHARED_DATA}: a synthetic trajectory of KITTI 00's "
                          f"length ({KITTI00_FRAMES} frames) was used instead")

    # the aligned poses both implementations start from (7dof, as the evaluate stage)
    res = ev.evaluate_odometry(gt, pred, "7dof")
    G, P = res.gt, res.pred
    lengths = ev.DEFAULT_SEGMENT_LENGTHS

    loop = segment_errors_loop(G, P, None, lengths, 10)
    vec = ev.segment_errors(G, P, None, lengths, 10)
    same_segments = (loop["first"] == vec.first.tolist() and loop["last"] == vec.last.tolist()
                     and loop["length"] == vec.length.tolist())
    if not same_segments:
        print("error: the loop and the vectorised search found different segments", file=sys.stderr)
        return 1
    max_rel = max(float(np.max(np.abs(np.asarray(loop[k]) - getattr(vec, k)) / np.maximum(np.abs(getattr(vec, k)),
                                                                                         1e-300)))
                  for k in ("t_err", "r_err")) if len(vec) else 0.0

    t_loop, t_vec = _interleaved(lambda: segment_errors_loop(G, P, None, lengths, 10),
                                 lambda: ev.segment_errors(G, P, None, lengths, 10), max(1, args.repeat))
    t_full = min(_timed(lambda: ev.evaluate_odometry(gt, pred, "7dof")) for _ in range(max(1, args.repeat)))
    result.update({
        "n_frames": int(len(G)),
        "n_segments": int(len(vec)),
        "loop_s": t_loop,
        "vectorised_s": t_vec,
        "speedup": t_loop / t_vec,
        "evaluate_odometry_s": t_full,
        "max_rel_diff": max_rel,
        "t_err_pct": res.summary()["t_err_pct"],
    })
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
