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
           "iter_frames"]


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
    out = np.zeros((len(starts), 6))
    pos = {s: k for k, s in enumerate(starts)}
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
            t = _to_tensor(imgs, device)
            for f, img in zip(ids, t):
                cache[f] = img
                if f - 1 in pos:
                    pending.append(f - 1)
                if len(pending) >= batch_size:
                    flush(pending)
                    for s in pending:          # frames no pending pair needs any more
                        if s not in pos or s + 1 not in pos:
                            cache.pop(s, None)
                    pending = []
            # drop what no future pair needs
            for f in list(cache):
                if f + 1 in pos and (f + 1) not in cache:
                    continue   # pair (f, f+1) still to come
                if f in pos and f + 1 not in cache:
                    continue
                if not any(p in (f, f - 1) for p in pending):
                    cache.pop(f)
        if pending:
            flush(pending)
    if not np.all(np.isfinite(out)):
        raise ValueError("predict_relative_pairs: the system predicted non-finite motions")
    return out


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
    """Median translation norm of the steps of a trajectory (or of ``[N, 4, 4]`` poses, or of ``[M, 6]`` /
    ``[M, 4, 4]`` motions passed as ``rel=``-style arrays via :func:`median_step_of_motions`)."""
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
