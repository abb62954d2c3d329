"""Pseudo labels and the motion loss: the labels of the "w/o PPnet" and constant-velocity rows, the
confidence, the gate and the per-pair errors (torch)."""

from __future__ import annotations

from typing import Any

import numpy as np

from motionhint.finetune.vectors import CENTRE, WINDOW, as_numpy

__all__ = ["centred_last_pose", "gt_target_in_centre", "ground_truth_labels", "constant_velocity_labels",
           "CV_CONFIDENCE", "confidence_from_uncertainty", "label_gate", "pair_errors", "pair_errors_authors",
           "invert_motions", "combine_sources"]

CV_CONFIDENCE = 1.0  # the constant-velocity hint's fixed confidence: every full-window pair passes any threshold < 1


# --------------------------------------------------------------------------------------------------------------
# pseudo labels from the ground truth (the "w/o PPnet" row)
# --------------------------------------------------------------------------------------------------------------

def centred_last_pose(rel_window: Any) -> np.ndarray:
    """The pose of the window's last frame in the centred frame, ``T_{centre<-19}`` ``[B, 4, 4]`` float64.

    ``rel_window[B, 19, 6]``: motion ``j`` goes from window frame ``j`` to ``j + 1``; the centre is frame 10, so
    the last frame's pose is the product of motions 10..18.
    """
    from motionhint import geometry

    rel = as_numpy(rel_window, np.float64)
    if rel.ndim != 3 or rel.shape[1:] != (WINDOW - 1, 6):
        raise ValueError(f"centred_last_pose: expected [B, {WINDOW - 1}, 6], got {list(rel.shape)}")
    T = geometry.vec_to_se3(rel[:, CENTRE:])                   # [B, 9, 4, 4]
    out = np.broadcast_to(np.eye(4), (rel.shape[0], 4, 4)).copy()
    for j in range(T.shape[1]):
        out = out @ T[:, j]
    return out


def gt_target_in_centre(gt_poses: Any, targets: Any) -> np.ndarray:
    """The ground-truth pose of each target ``T`` in the centred frame of its window,
    ``inv(G_{T-10}) @ G_T`` ``[B, 4, 4]`` (``gt_poses[N, 4, 4]`` camera-to-world, ``T >= 10``)."""
    from motionhint import geometry

    G = as_numpy(gt_poses, np.float64)
    t = as_numpy(targets, np.int64).reshape(-1)
    if np.any(t < WINDOW - CENTRE) or np.any(t >= len(G)):
        raise ValueError(f"gt_target_in_centre: targets must be in [{WINDOW - CENTRE}, {len(G) - 1}]")
    return geometry.invert_se3(G[t - (WINDOW - CENTRE)]) @ G[t]


def ground_truth_labels(rel_window: Any, target_in_centre: Any) -> np.ndarray:
    """Eqn 3 with ``p_t^m`` replaced by the ground truth: ``se(inv(T'_{t-1}) @ T^g_t)`` ``[B, 6]`` float64.

    ``T'_{t-1}`` is the pose of the frame before the target in the centred frame, chained from the SSM-VO's own
    predicted motions (:func:`centred_last_pose`); ``T^g_t`` is the target's ground-truth pose in the centred
    frame (:func:`gt_target_in_centre`). The two are in different scales (the SSM-VO's vs metres): the paper's
    point about why this row harms the system.
    """
    from motionhint import geometry

    prev = centred_last_pose(rel_window)
    tgt = as_numpy(target_in_centre, np.float64)
    if tgt.shape != prev.shape:
        raise ValueError(f"ground_truth_labels: {list(tgt.shape)} target poses for {len(prev)} windows")
    return geometry.se3_to_vec(geometry.invert_se3(prev) @ tgt)


def constant_velocity_labels(rel_window: Any) -> np.ndarray:
    """The constant-velocity hint: the label of the motion ``T-1 -> T`` is the previous motion ``T-2 -> T-1``,
    the last of the window's 19 stored motions (``rel_window[B, 19, 6]``, entries ``T-19 .. T-1``), ``[B, 6]``
    float64. Only the last entry is read; the full window is still required so that exactly the pairs a PPnet
    could label get one."""
    rel = as_numpy(rel_window, np.float64)
    if rel.ndim != 3 or rel.shape[1:] != (WINDOW - 1, 6):
        raise ValueError(f"constant_velocity_labels: expected [B, {WINDOW - 1}, 6], got {list(rel.shape)}")
    return rel[:, -1].copy()


# --------------------------------------------------------------------------------------------------------------
# the motion loss (torch)
# --------------------------------------------------------------------------------------------------------------

def confidence_from_uncertainty(u: Any, use_uncertainty: bool = True) -> Any:
    """``c = 1000 ** (-1000 u)`` (:func:`motionhint.ppnet.labels.confidence`), or 1 where uncertainties are not used."""
    import torch

    from motionhint.ppnet.labels import confidence

    u = torch.as_tensor(u, dtype=torch.float32)
    return confidence(u) if use_uncertainty else torch.ones_like(u)


def label_gate(confidence: Any, valid: Any, threshold: float, use_threshold: bool = True) -> Any:
    """Which labels are used: a valid window and, with the threshold on, ``c > threshold``."""
    import torch

    valid = torch.as_tensor(valid, dtype=torch.bool)
    if not use_threshold:
        return valid.clone()
    return valid & (torch.as_tensor(confidence) > threshold)


def pair_errors(label: Any, pred: Any, confidence: Any, gate: Any) -> Any:
    """Per-pair motion error ``c * || label - pred ||_2`` over the 6-vector, 0 where ``gate`` is False.

    ``label`` is constant (no gradient); the gradient flows into ``pred``. Ungated rows take no part in the
    norm, so they contribute neither value nor gradient.
    """
    import torch

    gate = torch.as_tensor(gate, dtype=torch.bool, device=pred.device)
    label = torch.as_tensor(label, dtype=pred.dtype, device=pred.device)
    c = torch.as_tensor(confidence, dtype=pred.dtype, device=pred.device)
    diff = torch.where(gate[:, None], label - pred, torch.zeros_like(pred))
    return torch.where(gate, c * torch.linalg.vector_norm(diff, dim=-1), torch.zeros_like(c))


def invert_motions(v: Any) -> Any:
    """The inverse motions of 6-vectors ``[..., 6]`` (``[t, r] -> [-R(r)^T t, -r]``), differentiable."""
    import torch

    from motionhint.geometry import axis_angle_to_matrix_torch

    R = axis_angle_to_matrix_torch(v[..., 3:])
    t = -(R.transpose(-1, -2) @ v[..., :3, None])[..., 0]
    return torch.cat([t, -v[..., 3:]], -1)


def pair_errors_authors(label: Any, pred: Any, confidence: Any, gate: Any) -> Any:
    """:func:`pair_errors` of the inverse motions, ``c * || se(L^-1) - se(P^-1) ||``: the authors' error of the
    pair t -> t+1, which they compare as the pose network's matrices ``M = rel^-1`` (trainer
    ``get_weak_supervision``); measured against the project's form by ``bench/motion_convention.py``."""
    import torch

    label = torch.as_tensor(label, dtype=pred.dtype, device=pred.device)
    return pair_errors(invert_motions(label), invert_motions(pred), confidence, gate)


def combine_sources(err_prev: Any, err_next: Any, source_weights: Any) -> Any:
    """Per-sample motion loss ``sw[:, 0] * err_prev + sw[:, 1] * err_next`` (see the module doc)."""
    import torch

    sw = torch.as_tensor(source_weights, dtype=err_prev.dtype, device=err_prev.device).detach()
    if sw.ndim != 2 or sw.shape[1] != 2 or sw.shape[0] != err_prev.shape[0]:
        raise ValueError(f"combine_sources: expected source weights [{err_prev.shape[0]}, 2], got {list(sw.shape)}")
    return sw[:, 0] * err_prev + sw[:, 1] * err_next
