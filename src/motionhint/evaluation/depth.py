"""Monocular depth metrics (Eigen et al.'s measures, MonoDepth2's evaluation). Pure numerics: arrays in, numbers
out, no I/O (the files: :mod:`motionhint.evaluation.files`)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from motionhint.errors import MotionHintError

__all__ = ["DEPTH_KEYS", "depth_errors", "depth_image_metrics", "aggregate_depth_metrics", "depth_metrics",
           "resize_depth"]

DEPTH_KEYS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Eigen et al.'s error measures of matching 1-D arrays of positive depths (MonoDepth2 definitions)."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25 ** 2)),
        "a3": float(np.mean(thresh < 1.25 ** 3)),
    }


def depth_image_metrics(pred: np.ndarray, gt: np.ndarray, min_depth: float = 1e-3, max_depth: float = 80.0,
                        median_scaling: bool = True) -> dict[str, float] | None:
    """The errors of one depth map ``[H, W]`` (see :func:`depth_metrics`); ``None`` without valid pixels.

    With ``median_scaling`` the record also holds the image's ``scale_ratio``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"depth_image_metrics: expected two [H, W] maps of one shape, got {list(pred.shape)} "
                         f"and {list(gt.shape)}")
    mask = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    if not mask.any():
        return None
    p = pred[mask]
    g = gt[mask]
    if not np.all(np.isfinite(p)):
        raise MotionHintError("depth: the predicted depth is not finite")
    ratio = None
    if median_scaling:
        mp = float(np.median(p))
        if not mp > 0:
            raise MotionHintError("depth: the median predicted depth is not positive")
        ratio = float(np.median(g)) / mp
        p = p * ratio
    p = np.clip(p, min_depth, max_depth)
    out = depth_errors(g, p)
    if ratio is not None:
        out["scale_ratio"] = ratio
    return out


def aggregate_depth_metrics(rows: Sequence[dict[str, float]]) -> dict[str, Any]:
    """Mean of per-image records over images, ``n_images``, and (with ratios) ``scale_ratio_median`` and
    ``scale_ratio_std`` (of the ratios divided by their median, as MonoDepth2 prints them)."""
    if not rows:
        raise MotionHintError("depth: no image has valid ground-truth depth")
    out: dict[str, Any] = {k: float(np.mean([r[k] for r in rows])) for k in DEPTH_KEYS}
    out["n_images"] = len(rows)
    ratios = np.asarray([r["scale_ratio"] for r in rows if "scale_ratio" in r])
    if len(ratios):
        med = float(np.median(ratios))
        out["scale_ratio_median"] = med
        out["scale_ratio_std"] = float(np.std(ratios / med))
    return out


def depth_metrics(pred: np.ndarray, gt: np.ndarray, min_depth: float = 1e-3, max_depth: float = 80.0,
                  median_scaling: bool = True) -> dict[str, Any]:
    """Depth metrics of predictions ``[H, W]`` or ``[N, H, W]`` against ground truth of the same shape.

    Per image (MonoDepth2's ``evaluate_depth``): valid pixels are those with finite ground truth in
    ``(min_depth, max_depth)`` (so ``gt == 0`` marks no depth); with ``median_scaling`` the prediction is
    multiplied by ``median(gt) / median(pred)`` over the valid pixels; predictions are clamped to
    ``[min_depth, max_depth]``; the errors of :func:`depth_errors` are computed. The result is the mean
    over the images that have valid pixels, with ``n_images`` and, with median scaling, the median and
    spread of the per-image ratios (``scale_ratio_median``, ``scale_ratio_std``).
    """
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"depth_metrics: pred {list(pred.shape)} and gt {list(gt.shape)} differ in shape")
    if pred.ndim == 2:
        pred, gt = pred[None], gt[None]
    if pred.ndim != 3:
        raise ValueError(f"depth_metrics: expected [H, W] or [N, H, W], got {list(pred.shape)}")
    rows = []
    for k in range(len(pred)):
        try:
            r = depth_image_metrics(pred[k], gt[k], min_depth, max_depth, median_scaling)
        except MotionHintError as e:
            raise MotionHintError(f"image {k}: {e}") from None
        if r is not None:
            rows.append(r)
    return aggregate_depth_metrics(rows)


def resize_depth(depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of depth maps ``[H, W]`` or ``[N, H, W]`` to ``shape = (H', W')`` (float32)."""
    import cv2

    d = np.asarray(depth, dtype=np.float32)
    h, w = int(shape[0]), int(shape[1])
    if d.ndim == 2:
        if d.shape == (h, w):
            return d.copy()
        return cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    if d.ndim != 3:
        raise ValueError(f"resize_depth: expected [H, W] or [N, H, W], got {list(d.shape)}")
    return np.stack([resize_depth(x, (h, w)) for x in d]) if len(d) else np.zeros((0, h, w), np.float32)
