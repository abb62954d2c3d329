"""Scale drift of imported SLAM trajectories along their kept segments.

    python bench/slam_drift.py [--project DIR] [--sources orbslam2_paired orbslam2_unpaired] [--min-frames 40]

For every kept segment of at least ``--min-frames`` frames of each source (``data/trajectories/<source>/NN.txt``
and ``segments.json``, what ``import_trajectories`` wrote), the ratio of the estimated to the true path length
over the segment's last fifth against the same ratio over its first fifth: 1.0 is no drift, 2.0 a trajectory
whose scale doubled along the segment. The truth is the dataset's ``poses/NN.txt``, or for sequences without
public poses the benchmark's ``diagnostics/poses/NN.txt`` (never used to choose data). Prints one line per source
and one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def path_length(positions: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1))) if len(positions) > 1 else 0.0


def fifth_ratio(est: np.ndarray, gt: np.ndarray) -> float | None:
    """(estimated / true length over the last fifth) / (the same over the first fifth) of two position tracks."""
    n = len(est)
    k = max(2, n // 5)
    g1, g5 = path_length(gt[:k]), path_length(gt[-k:])
    e1, e5 = path_length(est[:k]), path_length(est[-k:])
    if min(g1, g5, e1) <= 1e-9:
        return None
    return (e5 / g5) / (e1 / g1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--project", default=str(ROOT))
    ap.add_argument("--sources", nargs="+", default=["orbslam2_paired", "orbslam2_unpaired"])
    ap.add_argument("--min-frames", type=int, default=40)
    args = ap.parse_args()

    import yaml

    from motionhint.trajectory import read_trajectory

    proj = Path(args.project)
    params = yaml.safe_load((proj / "params.yaml").read_text(encoding="utf-8"))
    tr = params["trajectories"]
    out: dict = {}
    for name in args.sources:
        src = tr["sources"][name]
        folder = proj / tr["out"] / name
        segments = json.loads((folder / "segments.json").read_text(encoding="utf-8"))
        dataset = proj / src["dataset"]
        ratios: list[dict] = []
        for seq, segs in sorted(segments.items()):
            est = read_trajectory(folder / f"{seq}.txt", "kitti-indexed")
            gt_file = dataset / "poses" / f"{seq}.txt"
            if not gt_file.is_file():
                gt_file = dataset / "diagnostics" / "poses" / f"{seq}.txt"
            gt = read_trajectory(gt_file, "kitti")
            for a, b in segs:
                if b - a + 1 < args.min_frames:
                    continue
                sel = (est.frames >= a) & (est.frames <= b)
                r = fifth_ratio(est.poses[sel][:, :3, 3], gt.poses[est.frames[sel]][:, :3, 3])
                if r is not None:
                    ratios.append({"sequence": seq, "frames": [int(a), int(b)], "ratio": round(r, 3)})
        vals = [d["ratio"] for d in ratios]
        worst = max(ratios, key=lambda d: abs(math.log(d["ratio"])), default=None)
        out[name] = {"segments": len(vals), "median_ratio": float(np.median(vals)) if vals else None,
                     "median_abs_log2": float(np.median(np.abs(np.log2(vals)))) if vals else None,
                     "largest": worst, "per_segment": ratios}
        print(f"{name}: {len(vals)} segments of >= {args.min_frames} frames, drift ratio median "
              f"{out[name]['median_ratio'] or float('nan'):.2f}x, largest {worst['ratio'] if worst else '-'}x "
              f"({worst['sequence'] if worst else '-'})")
    print(json.dumps({"bench": "slam_drift", "min_frames": args.min_frames, "sources": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
