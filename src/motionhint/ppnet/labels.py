"""Phase-3 geometry: relative motions -> window poses, pseudo labels, confidence.

What the Pose Manager needs besides the network and its checkpoint: the reference-frame modes of
``centralize`` (see :mod:`motionhint.ppnet.windows`), the window inputs built from stored motions, and
PPnet's pseudo label with its uncertainty and confidence.

Phase 3 helpers
    :func:`centralize_relative` turns the 19 relative motions before a target into the 20 input poses;
    :func:`pseudo_label` runs PPnet and returns the motion (target-1 -> target) it implies together with the
    uncertainty ``u = sum_j exp(logvar_j)``; :func:`confidence` is ``1000 ** (-1000 u)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from motionhint import geometry as geo
from motionhint.ppnet.model import POSE_DIM

__all__ = ["CONFIDENCE_BASE", "CONFIDENCE_SLOPE", "CENTRALIZE_MODES", "centralize_mode", "centre_index",
    "window_inputs", "centralize_relative", "uncertainty", "confidence", "pseudo_label"]

CONFIDENCE_BASE = 1000.0
CONFIDENCE_SLOPE = 1000.0


CENTRALIZE_MODES = ("middle", "first", "start")


def centralize_mode(value: Any) -> str:
    """The reference-frame mode of a ``centralize`` setting: ``true`` -> ``middle``, ``false`` -> ``start``
    (the paper's "without pose centralization"), or one of :data:`CENTRALIZE_MODES` as it is."""
    if isinstance(value, bool):
        return "middle" if value else "start"
    if isinstance(value, str) and value in CENTRALIZE_MODES:
        return value
    raise ValueError(f"centralize must be true or false, or one of {', '.join(CENTRALIZE_MODES)}; got {value!r}")


def centre_index(seq_len: int, centralize: Any) -> int:
    """Index of the window frame the chained poses start from: the middle input frame (``seq_len // 2``) or
    the first one (``first``, and ``start``, whose poses are then re-based on the trajectory's start)."""
    return seq_len // 2 if centralize_mode(centralize) == "middle" else 0


def _cumprod_torch(M: torch.Tensor) -> torch.Tensor:
    """Left-to-right cumulative matrix products along dim -3: ``out_k = M_0 @ M_1 @ ... @ M_k``.

    A Hillis-Steele scan: ``ceil(log2 n)`` batched products instead of ``n`` sequential ones.
    """
    n = M.shape[-3]
    d = 1
    while d < n:
        M = torch.cat([M[..., :d, :, :], M[..., :-d, :, :] @ M[..., d:, :, :]], -3)
        d *= 2
    return M


def _chain_torch(rel: torch.Tensor, centre: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations ``[..., n+1, 3, 3]`` and translations ``[..., n+1, 3]`` of ``T_{centre<-frame}``.

    Walking out from the centre: ``T_{c<-f} = rel_{c+1} @ ... @ rel_f`` after it and
    ``T_{c<-f} = inv(rel_c) @ ... @ inv(rel_{f+1})`` before it (both as cumulative products).
    """
    n = rel.shape[-2]
    lead = rel.shape[:-2]
    R_rel = geo.axis_angle_to_matrix_torch(rel[..., 3:])
    t_rel = rel[..., :3, None]
    fwd_n, bwd_n = n - centre, centre
    m = max(fwd_n, bwd_n)
    # forward factors rel_{c+1..n} and backward factors inv(rel_c), inv(rel_{c-1}), ..., inv(rel_1)
    Rf, tf = R_rel[..., centre:, :, :], t_rel[..., centre:, :, :]
    Rb = R_rel[..., :centre, :, :].flip(-3).transpose(-1, -2)
    tb = -(Rb @ t_rel[..., :centre, :, :].flip(-3))

    def homog(R: torch.Tensor, t: torch.Tensor, count: int) -> torch.Tensor:
        top = torch.cat([R, t], -1)
        bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=rel.dtype, device=rel.device)
        bottom[..., 0, 3] = 1.0
        T = torch.cat([top, bottom], -2)
        if count < m:
            pad = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(lead + (m - count, 4, 4))
            T = torch.cat([T, pad], -3)
        return T

    both = _cumprod_torch(torch.stack([homog(Rf, tf, fwd_n), homog(Rb, tb, bwd_n)], 0))
    fwd, bwd = both[0, ..., :fwd_n, :, :], both[1, ..., :bwd_n, :, :].flip(-3)
    centre_T = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(lead + (1, 4, 4))
    T = torch.cat([bwd, centre_T, fwd], -3)
    return T[..., :3, :3], T[..., :3, 3]


def _chain_numpy(rel: np.ndarray, centre: int) -> tuple[np.ndarray, np.ndarray]:
    R_rel = geo.axis_angle_to_matrix(rel[..., 3:])
    t_rel = rel[..., :3]
    n = rel.shape[-2]
    R = np.empty(rel.shape[:-2] + (n + 1, 3, 3))
    t = np.empty(rel.shape[:-2] + (n + 1, 3))
    R[..., centre, :, :] = np.eye(3)
    t[..., centre, :] = 0.0
    for f in range(centre + 1, n + 1):
        R[..., f, :, :] = R[..., f - 1, :, :] @ R_rel[..., f - 1, :, :]
        t[..., f, :] = t[..., f - 1, :] + np.einsum("...ij,...j->...i", R[..., f - 1, :, :], t_rel[..., f - 1, :])
    for f in range(centre - 1, -1, -1):
        R[..., f, :, :] = R[..., f + 1, :, :] @ np.swapaxes(R_rel[..., f, :, :], -1, -2)
        t[..., f, :] = t[..., f + 1, :] - np.einsum("...ij,...j->...i", R[..., f, :, :], t_rel[..., f, :])
    return R, t


def _check_rel(rel: Any, name: str) -> None:
    shape = tuple(rel.shape)
    if len(shape) < 2 or shape[-1] != POSE_DIM or shape[-2] < 1:
        raise ValueError(f"{name}: expected relative motions [..., n, 6], got {list(shape)}")


def _from_origin(R: Any, t: Any, origin: Any) -> tuple[Any, Any]:
    """``origin[..., 4, 4] @ (R, t)`` for every frame: window poses re-based on the trajectory's start."""
    if hasattr(R, "detach"):
        o = torch.as_tensor(origin, dtype=R.dtype, device=R.device)
        Ro, to = o[..., None, :3, :3], o[..., None, :3, 3]
        return Ro @ R, to + (Ro @ t[..., None])[..., 0]
    o = np.asarray(origin, dtype=np.float64)
    Ro, to = o[..., None, :3, :3], o[..., None, :3, 3]
    return Ro @ R, to + np.einsum("...ij,...j->...i", Ro, t)


def window_inputs(rel: Any, centralize: Any = True, origin: Any = None) -> Any:
    """The ``n + 1`` window poses (6-vectors) from ``n`` relative motions ``rel[..., n, 6]``.

    ``rel[..., k-1, :] = vec(inv(G_{k-1}) @ G_k)`` for the frames ``0..n`` before the target. ``middle``
    (``true``): the poses are ``T_{c<-f}`` with ``c = (n + 1) // 2`` (10 for 19 motions); ``first``: relative
    to the window's first frame; ``start`` (``false``): ``origin[..., 4, 4] @ T_{0<-f}``, with ``origin`` the
    pose of the window's first frame relative to the trajectory's start (None: the window starts there).
    torch tensors (differentiable) or numpy arrays (float64) in, same kind out.
    """
    _check_rel(rel, "window_inputs")
    n = rel.shape[-2]
    mode = centralize_mode(centralize)
    centre = centre_index(n + 1, mode)
    if isinstance(rel, np.ndarray) or not hasattr(rel, "detach"):
        rel = np.asarray(rel, dtype=np.float64)
        R, t = _chain_numpy(rel, centre)
        if mode == "start" and origin is not None:
            R, t = _from_origin(R, t, origin)
        return np.concatenate([t, geo.matrix_to_axis_angle(R)], -1)
    R, t = _chain_torch(rel, centre)
    if mode == "start" and origin is not None:
        R, t = _from_origin(R, t, origin)
    return torch.cat([t, geo.matrix_to_axis_angle_torch(R)], -1)


def centralize_relative(rel: Any) -> Any:
    """``rel[B, 19, 6]`` (torch or numpy) -> centred poses ``[B, 20, 6]``: 6-vectors of ``T_{centre<-frame}``.

    ``rel_k = vec(inv(G_{k-1}) @ G_k)`` are the motions between the 20 frames before the target (project
    convention); the centre is index 10, whose pose is the identity (a zero vector).
    """
    return window_inputs(rel, centralize=True)


def uncertainty(logvar: Any) -> Any:
    """``u = sum_j exp(logvar_j)`` over the last axis (torch or numpy)."""
    if hasattr(logvar, "detach"):
        return logvar.exp().sum(-1)
    return np.exp(np.asarray(logvar, dtype=np.float64)).sum(-1)


def confidence(u: Any) -> Any:
    """``1000 ** (-1000 * u)``, computed as ``exp(-1000 * ln(1000) * u)`` (torch, numpy or a float)."""
    c = CONFIDENCE_SLOPE * math.log(CONFIDENCE_BASE)
    if hasattr(u, "detach"):
        return (-c * u).exp()
    if isinstance(u, (float, int)):
        return math.exp(-c * float(u))
    return np.exp(-c * np.asarray(u, dtype=np.float64))


def pseudo_label(model: Any, rel: torch.Tensor, centralize: Any = True,
                 origin: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    """PPnet's pseudo label for the motion (target-1 -> target) and its uncertainty.

    ``rel[B, seq_len - 1, 6]`` are the relative motions (project convention) between the ``seq_len`` frames
    before the target. The window poses are built as in training (:func:`window_inputs`; ``origin[B, 4, 4]``
    for ``start``: the pose of the window's first frame relative to the trajectory's start), PPnet
    predicts the target's pose ``SE(mean) = T_{c<-t}``, and the label is
    ``vec(inv(T_{c<-t-1}) @ SE(mean)) = vec(T_{t-1<-t})``, i.e. in the same convention as ``rel``.
    Returns ``(label[B, 6], u[B])`` with ``u = sum_j exp(logvar_j)``, in ``rel``'s dtype. Differentiable in
    ``rel`` and in the model's parameters (wrap in ``torch.no_grad()`` for a frozen PPnet).
    """
    _check_rel(rel, "pseudo_label")
    n = rel.shape[-2]
    seq_len = getattr(model, "seq_len", n + 1)
    if n + 1 != seq_len:
        raise ValueError(f"pseudo_label: the model reads {seq_len} poses, so it needs {seq_len - 1} relative "
                         f"motions, got {n}")
    mode = centralize_mode(centralize)
    centre = centre_index(n + 1, mode)
    R, t = _chain_torch(rel, centre)
    if mode == "start" and origin is not None:
        R, t = _from_origin(R, t, origin)
    poses = torch.cat([t, geo.matrix_to_axis_angle_torch(R)], -1)
    p = next(model.parameters())
    mean, logvar = model(poses.to(dtype=p.dtype, device=p.device))
    mean = mean.to(dtype=rel.dtype, device=rel.device)
    logvar = logvar.to(dtype=rel.dtype, device=rel.device)
    R_prev, t_prev = R[..., -1, :, :], t[..., -1, :]
    R_mean = geo.axis_angle_to_matrix_torch(mean[..., 3:])
    R_prev_t = R_prev.transpose(-1, -2)
    R_label = R_prev_t @ R_mean
    t_label = (R_prev_t @ (mean[..., :3] - t_prev)[..., None])[..., 0]
    label = torch.cat([t_label, geo.matrix_to_axis_angle_torch(R_label)], -1)
    return label, uncertainty(logvar)
