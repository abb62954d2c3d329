"""Inference with a trained SSM-VO system: trajectories, depth maps, the scale of its steps.

Images are read and resized exactly as for training (:func:`motionhint.ssmvo.data.load_image_resized`).
``predict_relative(img_a, img_b)`` of a system gives the 6-vector of ``rel = inv(G_a) @ G_b`` for a pair of
consecutive frames (a earlier), so a trajectory chains ``G_0 = I``, ``G_{i+1} = G_i @ SE(rel_i)``.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch

from motionhint import geometry
from motionhint.ssmvo.data import load_image_resized
from motionhint.trajectory import Trajectory

__all__ = ["predict_trajectory", "predict_relative_pairs", "predict_depth_sequence", "median_step",
           "median_step_of_motions", "iter_frames", "step_scale",
           "sequence_depth_metrics"]


def _device(device: Any) -> torch.device:
    from motionhint.runtime import resolve_device

    if isinstance(device, torch.device):
        return device
    return resolve_device("auto" if device is None else str(device))


def iter_frames(sequence: Any, frames: Sequence[int], height: int, width: int, side: int = 2,
                chunk: int = 16) -> Iterator[tuple[list[int], np.ndarray]]:
    """Chunks ``(frame ids, uint8 [n, H, W, 3])`` of the listed frames, decoded by a small thread pool."""
    frames = [int(f) for f in frames]
    with ThreadPoolExecutor(2) as pool:
        for lo in range(0, len(frames), chunk):
            ids = frames[lo: lo + chunk]
            imgs = list(pool.map(lambda f: load_image_resized(sequence.image_path(f, side=side), height, width), ids))
            yield ids, np.stack(imgs)


def _to_tensor(imgs: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(imgs).permute(0, 3, 1, 2).to(device=device, dtype=torch.float32).div_(255.0)


class _EvalMode:
    """Eval mode and no autograd inside; the previous mode restored after."""

    def __init__(self, system: torch.nn.Module):
        self.system = system
        self.was_training = system.training

    def __enter__(self) -> None:
        self.system.eval()
        self._ctx = torch.inference_mode()
        self._ctx.__enter__()

    def __exit__(self, *exc: Any) -> None:
        self._ctx.__exit__(*exc)
        self.system.train(self.was_training)


def predict_relative_pairs(system: Any, sequence: Any, starts: Iterable[int], height: int, width: int,
                           batch_size: int = 16, device: Any = "auto", side: int = 2) -> np.ndarray:
    """6-vectors ``[M, 6]`` float64 of the motions ``starts[k] -> starts[k] + 1`` predicted by ``system``."""
    starts = [int(s) for s in starts]
    n = int(sequence.num_frames)
    if any(s < 0 or s + 1 >= n for s in starts):
        raise ValueError(f"predict_relative_pairs: pair starts must be in 0..{n - 2}")
    if not starts:
        return np.zeros((0, 6))
    device = _device(device)
    system.to(device)
    # the frames needed, each decoded once
    needed = sorted(set(starts) | {s + 1 for s in starts})
    unique = sorted(set(starts))
    out = np.zeros((len(unique), 6))
    pos = {s: k for k, s in enumerate(unique)}
    cache: dict[int, torch.Tensor] = {}
    pending: list[int] = []

    def flush(pairs: list[int]) -> None:
        a = torch.stack([cache[s] for s in pairs])
        b = torch.stack([cache[s + 1] for s in pairs])
        rel = system.predict_relative(a, b)
        rel = rel.detach().double().cpu().numpy().reshape(len(pairs), 6)
        for s, r in zip(pairs, rel):
            out[pos[s]] = r

    with _EvalMode(system):
        for ids, imgs in iter_frames(sequence, needed, height, width, side=side, chunk=max(2, batch_size)):
            for f, img in zip(ids, _to_tensor(imgs, device)):
                cache[f] = img
                if f - 1 in pos:
                    pending.append(f - 1)
                if len(pending) >= batch_size:
                    flush(pending)
                    pending = []
                    # keep only frames that start a pair whose second frame is still to come
                    for g in [g for g in cache if not (g in pos and g + 1 > f)]:
                        del cache[g]
        if pending:
            flush(pending)
    if not np.all(np.isfinite(out)):
        raise ValueError("predict_relative_pairs: the system predicted non-finite motions")
    return out[[pos[s] for s in starts]]


def predict_trajectory(system: Any, sequence: Any, height: int, width: int, batch_size: int = 16,
                       device: Any = "auto", side: int = 2) -> Trajectory:
    """The trajectory of every frame of ``sequence``: ``G_0 = I``, ``G_{i+1} = G_i @ SE(rel_i)``."""
    n = int(sequence.num_frames)
    if n < 2:
        raise ValueError(f"predict_trajectory: sequence has {n} frame(s); need at least 2")
    rel = predict_relative_pairs(system, sequence, range(n - 1), height, width, batch_size, device, side)
    poses = geometry.relative_to_absolute(geometry.vec_to_se3(rel))
    stamps = None
    try:
        stamps = np.asarray(sequence.times, dtype=np.float64)
        if stamps.shape != (n,):
            stamps = None
    except Exception:   # noqa: BLE001 - timestamps are optional for a trajectory
        stamps = None
    return Trajectory(poses=poses, frames=np.arange(n, dtype=np.int64), stamps=stamps)


def predict_depth_sequence(system: Any, sequence: Any, height: int, width: int, batch_size: int = 16,
                           device: Any = "auto", frames: Sequence[int] | None = None,
                           side: int = 2) -> np.ndarray:
    """Predicted depth ``[N, H, W]`` float16 (metres up to the system's unknown scale) of every frame
    (or of ``frames``)."""
    device = _device(device)
    system.to(device)
    frames = list(range(int(sequence.num_frames))) if frames is None else [int(f) for f in frames]
    out = np.zeros((len(frames), height, width), dtype=np.float16)
    k = 0
    with _EvalMode(system):
        for _ids, imgs in iter_frames(sequence, frames, height, width, side=side, chunk=max(1, batch_size)):
            d = system.predict_depth(_to_tensor(imgs, device))
            d = d.detach().float().cpu().numpy().reshape(len(imgs), height, width)
            if not np.all(np.isfinite(d)):
                raise ValueError("predict_depth_sequence: the system predicted non-finite depth")
            out[k: k + len(imgs)] = d.astype(np.float16)
            k += len(imgs)
    return out


def median_step(traj: Any) -> float:
    """Median translation norm of the steps ``inv(G_{k-1}) @ G_k`` of a Trajectory (or of poses ``[N, 4, 4]``)."""
    poses = traj.poses if isinstance(traj, Trajectory) else np.asarray(traj, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 2:
        raise ValueError("median_step: need a trajectory of at least 2 poses [N, 4, 4]")
    rel = geometry.absolute_to_relative(poses)
    return float(np.median(np.linalg.norm(rel[:, :3, 3], axis=-1)))


def median_step_of_motions(rel: Any) -> float:
    """Median translation norm of motions ``[M, 6]`` (6-vectors) or ``[M, 4, 4]``."""
    rel = np.asarray(rel, dtype=np.float64)
    if rel.ndim == 2 and rel.shape[1] == 6:
        t = rel[:, :3]
    elif rel.ndim == 3 and rel.shape[1:] == (4, 4):
        t = rel[:, :3, 3]
    else:
        raise ValueError(f"median_step_of_motions: expected [M, 6] or [M, 4, 4], got {list(rel.shape)}")
    if len(t) == 0:
        raise ValueError("median_step_of_motions: no motions")
    return float(np.median(np.linalg.norm(t, axis=-1)))


def step_scale(system: Any, kitti: Any, sequences: Sequence[str], height: int, width: int, stride: int = 1,
               batch_size: int = 16, device: Any = "auto", side: int = 2) -> dict[str, Any]:
    """The scale of the predicted steps on ``sequences``: the median translation norm of the motions
    ``k -> k + 1`` for ``k = 0, stride, 2 stride, ...`` of every sequence (pooled), and the same on the
    ground truth where ``kitti.ground_truth(name)`` has one (``None`` when no listed sequence has any)."""
    if stride < 1:
        raise ValueError("step_scale: stride must be >= 1")
    pred_all, gt_all = [], []
    per_pred: dict[str, float] = {}
    per_gt: dict[str, float] = {}
    for name in sequences:
        seq = kitti.sequence(name)
        n = int(seq.num_frames)
        if n < 2:
            continue
        starts = np.arange(0, n - 1, stride)
        rel = predict_relative_pairs(system, seq, starts, height, width, batch_size, device, side)
        norms = np.linalg.norm(rel[:, :3], axis=-1)
        per_pred[str(name)] = float(np.median(norms))
        pred_all.append(norms)
        gt = kitti.ground_truth(name)
        if gt is not None:
            g = geometry.absolute_to_relative(gt.poses)[starts]
            gn = np.linalg.norm(g[:, :3, 3], axis=-1)
            per_gt[str(name)] = float(np.median(gn))
            gt_all.append(gn)
    if not pred_all:
        raise ValueError("step_scale: no sequence with at least 2 frames")
    out: dict[str, Any] = {
        "median_step_m": float(np.median(np.concatenate(pred_all))),
        "median_step_per_sequence": per_pred,
        "gt_median_step_m": float(np.median(np.concatenate(gt_all))) if gt_all else None,
        "gt_median_step_per_sequence": per_gt,
        "step_stride": int(stride),
        "steps_used": int(sum(len(p) for p in pred_all)),
    }
    if out["gt_median_step_m"]:
        out["step_scale_ratio"] = out["median_step_m"] / out["gt_median_step_m"]
    return out


def sequence_depth_metrics(pred: np.ndarray, sequence: Any, frames: Sequence[int] | None = None,
                           **kwargs: Any) -> dict[str, Any] | None:
    """Depth metrics (:func:`motionhint.evaluation.depth.depth_metrics`, median scaling by default) of predictions
    ``[N, h, w]`` against the sequence's ground-truth depth (predictions resized to its size), or None when the
    sequence has no depth."""
    from motionhint.evaluation.depth import depth_metrics, resize_depth

    frames = list(range(len(pred))) if frames is None else [int(f) for f in frames]
    if len(frames) != len(pred):
        raise ValueError("sequence_depth_metrics: one frame index per prediction needed")
    if not frames or sequence.depth_path(frames[0]) is None:
        return None
    gts, preds = [], []
    for k, f in enumerate(frames):
        gt = sequence.load_depth(f)
        if gt is None:
            continue
        gts.append(gt)
        preds.append(resize_depth(pred[k].astype(np.float32), gt.shape))
    if not gts:
        return None
    return depth_metrics(np.stack(preds), np.stack(gts), **kwargs)
