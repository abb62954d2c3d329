"""The +1 pair's motion error in the project's convention against the authors'.

The project compares the label and the prediction of the pair t -> t+1 as relative motions ``rel = inv(M)``
(``|| se(L) - se(P) ||``, :func:`motionhint.finetune.pseudo_labels.pair_errors`); the authors' trainer compares
the pose network's matrices ``M`` (``cam_T_cam``, their ``get_weak_supervision``), i.e. ``|| se(L^-1) - se(P^-1) ||``
in the project's terms. The rotation parts agree exactly (the axis-angle of an inverse is the negated vector); the
translations differ by the rotation of the translation (``t -> -R^T t``).

Data: the real motions of KITTI 00 (``../shared/data``: ground truth as the label, ORB-SLAM2's stereo estimate as
the prediction, the gap only depends on how far apart the two are and on the rotation between the frames), and
the same ground truth against a prediction with an SSM-VO's typical error (translation x (1 + 5 %) and a 0.1 deg
rotation error, seeded). Reported for one batch of 12 pairs (seed 0) and for every pair of the sequence: the
relative gap ``|e_authors - e_project| / e_project`` of the error values and the cosine between the two errors'
gradients with respect to the prediction.

Usage: ``python bench/motion_convention.py [--batch 12] [--seed 0]``; prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def gaps(label: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Relative gaps of the error values and gradient cosines over the rows of ``label``, ``pred`` ``[N, 6]``."""
    import torch

    from motionhint.finetune.pseudo_labels import pair_errors, pair_errors_authors

    L = torch.tensor(label, dtype=torch.float64)
    P = torch.tensor(pred, dtype=torch.float64, requires_grad=True)
    ones = torch.ones(len(L), dtype=torch.float64)
    gate = torch.ones(len(L), dtype=torch.bool)
    ours = pair_errors(L, P, ones, gate)
    g_ours = torch.autograd.grad(ours.sum(), P)[0]
    theirs = pair_errors_authors(L, P, ones, gate)
    g_theirs = torch.autograd.grad(theirs.sum(), P)[0]
    ours, theirs = ours.detach(), theirs.detach()
    rel = ((theirs - ours).abs() / ours.clamp(min=1e-12)).numpy()
    cos = torch.nn.functional.cosine_similarity(g_ours, g_theirs, dim=1).numpy()
    return {"pairs": int(len(L)), "mean_error_project": float(ours.mean()), "mean_error_authors": float(theirs.mean()),
            "relative_gap_of_the_mean": float(abs(theirs.mean() - ours.mean()) / ours.mean()),
            "relative_gap_median": float(np.median(rel)), "relative_gap_max": float(rel.max()),
            "gradient_cosine_min": float(cos.min()), "gradient_cosine_median": float(np.median(cos))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO / "src"))
    from motionhint import geometry
    from motionhint.trajectory import read_trajectory

    gt_path = SHARED_DATA / "kitti_odometry" / "poses" / "00.txt"
    orb_path = SHARED_DATA / "orbslam2" / "KITTI_00_ORB_stereo.txt"
    if not gt_path.is_file() or not orb_path.is_file():
        print(json.dumps({"ran": False, "reason": f"KITTI 00 poses not found under {SHARED_DATA}"}))
        return 0
    gt = geometry.se3_to_vec(geometry.absolute_to_relative(read_trajectory(gt_path, "kitti").poses))
    orb = geometry.se3_to_vec(geometry.absolute_to_relative(read_trajectory(orb_path, "kitti").poses))
    rng = np.random.default_rng(args.seed)
    noisy = gt.copy()
    noisy[:, :3] *= 1.05
    axis = rng.standard_normal((len(gt), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    noisy[:, 3:] += np.deg2rad(0.1) * axis
    batch = np.sort(rng.choice(len(gt), size=args.batch, replace=False))
    out = {"ran": True, "sequence": "00", "batch_rows": batch.tolist(),
           "rotation_deg_between_frames_median": float(np.rad2deg(np.median(np.linalg.norm(gt[:, 3:], axis=1)))),
           "orbslam2": {"batch": gaps(gt[batch], orb[batch]), "sequence": gaps(gt, orb)},
           "ssmvo_like": {"batch": gaps(gt[batch], noisy[batch]), "sequence": gaps(gt, noisy)}}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
