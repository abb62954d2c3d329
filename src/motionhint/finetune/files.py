"""A fine-tune's file edges: the training sequences' ground-truth poses in, the test sequences'
trajectories and depth maps out."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from motionhint.errors import DatasetError

__all__ = ["write_predictions", "ground_truth_poses"]


def write_predictions(system: Any, dataset_root: str | Path, sequences: Sequence[str], out_dir: str | Path,
                      height: int, width: int, batch_size: int, device: Any, depth_stride: int = 1) -> dict[str, Any]:
    """``<out_dir>/trajectories/NN.txt`` (KITTI, every frame) and ``<out_dir>/depth/NN.npz`` (``depth``
    float16 ``[M, H, W]`` of the frames ``0, stride, 2 stride, ...`` listed in ``frames``) of each test
    sequence; returns the frame counts and median steps."""
    from motionhint.fileio import atomic_path
    from motionhint.kitti import KittiOdometry
    from motionhint.ssmvo.inference import median_step, predict_depth_sequence, predict_trajectory
    from motionhint.trajectory import write_trajectory

    kitti = KittiOdometry(dataset_root)
    out = Path(out_dir)
    info: dict[str, Any] = {}
    for name in sequences:
        seq = kitti.sequence(name)
        traj = predict_trajectory(system, seq, height, width, batch_size, device)
        write_trajectory(out / "trajectories" / f"{seq.name}.txt", traj, "kitti")
        frames = np.arange(0, len(traj), int(depth_stride), dtype=np.int64)
        depth = predict_depth_sequence(system, seq, height, width, batch_size, device, frames=frames.tolist())
        target = out / "depth" / f"{seq.name}.npz"
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, depth=depth, frames=frames)
        info[seq.name] = {"frames": len(traj), "median_step": median_step(traj)}
    return info


def ground_truth_poses(dataset_root: str | Path, sequences: Sequence[str],
                       required: bool = True) -> dict[int, np.ndarray]:
    """``{sequence number: [N, 4, 4]}`` ground truth of the training sequences (the "w/o PPnet" labels; with
    ``required=False`` those that have it, for the label diagnostics)."""
    from motionhint.kitti import KittiOdometry

    kitti = KittiOdometry(dataset_root)
    out = {}
    for name in sequences:
        traj = kitti.ground_truth(name)
        if traj is None and not required:
            continue
        if traj is None:
            raise DatasetError(f"label_source 'ground_truth' needs the ground truth of training sequence {name}",
                               kitti.pose_path(name))
        out[int(name)] = traj.poses
    return out
