"""Training and test windows cut from pose segments; their scaling and validation split.

Windows
    A training window is 21 consecutive frames of one trajectory segment (20 inputs and the target); windows
    never span two segments (a ground-truth sequence is one segment). Every pose of a window is re-expressed
    in the frame of a reference frame of the window, ``T_{ref<-f} = inv(G_ref) @ G_f``, and written as a
    6-vector ``[tx, ty, tz, rx, ry, rz]`` (axis-angle rotation); the target is expressed the same way.

    ``centralize`` (a variant's switch, and ``ppnet.json``'s) selects the reference frame:

    * ``middle`` (``true``): the middle input frame, index ``seq_len // 2`` (10), which becomes the identity
      (the paper's "pose centralization").
    * ``start`` (``false``, the paper's "w/o pose centralization"): the start of the trajectory, i.e. the poses
      as measured from the beginning of the drive, with all the drift accumulated since then. In PPnet
      training the reference is the first pose of the window's segment (a ground-truth sequence is one
      segment, so its frame 0); in phase 3 the Pose Manager chains every stored motion from frame 1 on to
      the window (``origin`` of :func:`~motionhint.ppnet.labels.window_inputs` /
      :func:`~motionhint.ppnet.labels.pseudo_label`).
    * ``first``: the first frame of the window (index 0), a bounded local re-basing like ``middle`` that
      only moves the origin to the window's end; what chaining a window's 19 motions from the identity gives.

"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from motionhint import geometry as geo
from motionhint.errors import DatasetError
from motionhint.ppnet.labels import centralize_mode, centre_index
from motionhint.ppnet.model import POSE_DIM


__all__ = ["Segment", "WindowSet", "make_windows", "scale_windows", "split_windows", "median_step", "to_tensor"]


@dataclass
class Segment:
    """A run of consecutive frames of one trajectory: ``poses[n, 4, 4]`` (camera-to-world) from ``first_frame``."""

    name: str              # e.g. "ground_truth/09" or "orbslam2_unpaired/11#2"
    sequence: str
    poses: np.ndarray
    first_frame: int = 0


@dataclass
class WindowSet:
    """Windows as network-ready 6-vectors (float64), with where each came from.

    ``inputs[W, L, 6]`` and ``targets[W, 6]`` are poses in the window's reference frame (see the module
    docstring); ``refs[W, 4, 4]`` is that frame's camera-to-world pose; ``group[W]`` indexes ``names`` and
    ``sequences``; ``start[W]`` is the frame index of each window's first frame.
    """

    inputs: np.ndarray
    targets: np.ndarray
    refs: np.ndarray
    group: np.ndarray
    start: np.ndarray
    names: list[str]
    sequences: list[str]
    centralize: Any            # the variant's setting (true / false / a mode of CENTRALIZE_MODES)

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def seq_len(self) -> int:
        return int(self.inputs.shape[1])

    def subset(self, idx: Any) -> "WindowSet":
        idx = np.asarray(idx)
        return dataclasses.replace(self, inputs=self.inputs[idx], targets=self.targets[idx], refs=self.refs[idx],
                                   group=self.group[idx], start=self.start[idx])

    def sequence_of(self) -> np.ndarray:
        """The sequence name of every window."""
        return np.asarray(self.sequences, dtype=object)[self.group] if len(self) else np.zeros(0, dtype=object)


def _windows_of(poses: np.ndarray, seq_len: int, centre: int,
                from_start: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = poses.shape[0]
    starts = np.arange(n - seq_len)
    ref = np.broadcast_to(poses[0], (len(starts), 4, 4)).copy() if from_start else poses[starts + centre]
    idx = starts[:, None] + np.arange(seq_len + 1)[None, :]
    P = geo.invert_se3(ref)[:, None] @ poses[idx]
    v = geo.se3_to_vec(P)
    return v[:, :seq_len], v[:, seq_len], ref


def make_windows(segments: Sequence[Segment], seq_len: int = 20, centralize: Any = True) -> WindowSet:
    """Every window of ``seq_len + 1`` consecutive frames inside each segment (none across segments); for
    ``start`` (``centralize: false``) every pose relative to the segment's first pose."""
    centre = centre_index(seq_len, centralize)
    from_start = centralize_mode(centralize) == "start"
    ins, tgs, refs, grp, st = [], [], [], [], []
    for g, seg in enumerate(segments):
        poses = np.asarray(seg.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"make_windows: segment {seg.name}: expected poses [n, 4, 4], got {list(poses.shape)}")
        if poses.shape[0] <= seq_len:
            continue
        x, y, r = _windows_of(poses, seq_len, centre, from_start)
        ins.append(x)
        tgs.append(y)
        refs.append(r)
        grp.append(np.full(len(x), g, dtype=np.int64))
        st.append(seg.first_frame + np.arange(len(x), dtype=np.int64))
    if ins:
        cat = np.concatenate
        return WindowSet(cat(ins), cat(tgs), cat(refs), cat(grp), cat(st), [s.name for s in segments],
                         [s.sequence for s in segments], centralize)
    return WindowSet(np.zeros((0, seq_len, POSE_DIM)), np.zeros((0, POSE_DIM)), np.zeros((0, 4, 4)),
                     np.zeros(0, np.int64), np.zeros(0, np.int64), [s.name for s in segments],
                     [s.sequence for s in segments], centralize)


def scale_windows(ws: WindowSet, factor: float | np.ndarray) -> WindowSet:
    """The same windows with every translation multiplied by ``factor`` (a scalar or one per window)."""
    f = np.asarray(factor, dtype=np.float64)
    if f.ndim not in (0, 1) or (f.ndim == 1 and len(f) != len(ws)):
        raise ValueError(f"scale_windows: expected a scalar or {len(ws)} factors, got shape {list(f.shape)}")
    inputs = ws.inputs.copy()
    targets = ws.targets.copy()
    if f.ndim == 0:
        inputs[..., :3] *= f
        targets[..., :3] *= f
    else:
        inputs[..., :3] *= f[:, None, None]
        targets[..., :3] *= f[:, None]
    return dataclasses.replace(ws, inputs=inputs, targets=targets)


def split_windows(ws: WindowSet, val_every: int = 10, val_block: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic train/validation split by contiguous blocks: ``(train_idx, val_idx)``.

    The windows, in their fixed order, are cut into ``max(val_every, W // val_block)`` contiguous blocks; block
    ``i`` is validation when ``i % val_every == val_every // 2``. Training windows that share a frame with a
    validation window of the same segment are dropped, so no frame is seen by both sets.
    """
    W = len(ws)
    n_blocks = max(val_every, W // max(val_block, 1))
    block = (np.arange(W) * n_blocks) // max(W, 1)
    val = block % val_every == val_every // 2
    if W == 0 or not val.any():
        raise DatasetError(f"only {W} training windows: too few for a validation split "
                           f"(need at least {val_every})")
    L = ws.seq_len
    keep = ~val
    for g in np.unique(ws.group[val]):
        in_g = np.flatnonzero(ws.group == g)
        vs = np.sort(ws.start[in_g][val[in_g]])
        s = ws.start[in_g]
        # training window [s, s+L] shares a frame with validation window [v, v+L] when |s - v| <= L
        overlap = np.searchsorted(vs, s + L, side="right") > np.searchsorted(vs, s - L, side="left")
        keep[in_g[overlap]] = False
    train_idx = np.flatnonzero(keep)
    if len(train_idx) == 0:
        raise DatasetError(f"only {W} windows: nothing left for training after the validation split")
    return train_idx, np.flatnonzero(val)


def median_step(segments: Sequence[Segment]) -> float:
    """Median translation per frame step over all segments (the scale of a set of trajectories)."""
    steps = [np.linalg.norm(geo.absolute_to_relative(np.asarray(s.poses))[:, :3, 3], axis=-1)
             for s in segments if len(s.poses) >= 2]
    if not steps:
        raise DatasetError("no frame steps to measure the scale of")
    return float(np.median(np.concatenate(steps)))


def to_tensor(x: np.ndarray) -> torch.Tensor:
    """Window arrays (inputs, targets) as a contiguous float32 tensor (PPnet's dtype)."""
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
