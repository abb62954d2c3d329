"""Evaluation of PPnet's next-pose predictions.

Evaluation
    :func:`evaluate_windows` scores next-pose predictions on the ground-truth test windows (09, 10), expressed
    like the training windows, against a constant-velocity model (next motion = last motion): mean next-pose
    position error (``trans_err_m``, always in metres) and rotation error (``rot_err_deg``), Gaussian NLL, the
    pass rate (confidence above the threshold), the Spearman correlation between ``u`` and the error, and the
    mean error of the windows that pass and of those that do not. The top level is at the scale PPnet was
    trained at (:func:`~motionhint.ppnet.scales.reference_scale`); ``scales`` repeats the figures at other
    input scales (``x0_5``, ``x2`` relative to it, and at each SSM-VO system's own scale), which is where
    scale augmentation shows.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from motionhint import geometry as geo
from motionhint.errors import DatasetError
from motionhint.ppnet.labels import confidence
from motionhint.ppnet.model import POSE_DIM
from motionhint.ppnet.params import TrainParams
from motionhint.ppnet.windows import WindowSet, scale_windows, to_tensor


__all__ = ["predict", "constant_velocity", "evaluate_windows", "evaluate_ppnet"]


def predict(model: Any, inputs: np.ndarray, batch: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """``(mean[W, 6], logvar[W, 6])`` of PPnet on ``inputs[W, L, 6]`` (float64 out, no gradients)."""
    means, logvars = [], []
    model.eval()
    with torch.no_grad():
        for i in range(0, len(inputs), batch):
            m, lv = model(to_tensor(inputs[i:i + batch]))
            means.append(m.double().numpy())
            logvars.append(lv.double().numpy())
    if not means:
        return np.zeros((0, POSE_DIM)), np.zeros((0, POSE_DIM))
    return np.concatenate(means), np.concatenate(logvars)


def _pose_errors(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position distance and rotation angle (degrees) between 4x4 poses in the same frame."""
    dt = np.linalg.norm(pred[..., :3, 3] - true[..., :3, 3], axis=-1)
    dR = np.swapaxes(true[..., :3, :3], -1, -2) @ pred[..., :3, :3]
    return dt, np.degrees(geo.rotation_angle(dR))


def constant_velocity(inputs: np.ndarray) -> np.ndarray:
    """The constant-velocity prediction ``T_{ref<-t} = T_{ref<-t-1} @ rel_{t-1}`` (4x4) of each window."""
    last = geo.vec_to_se3(inputs[:, -1])
    prev = geo.vec_to_se3(inputs[:, -2])
    return last @ (geo.invert_se3(prev) @ last)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x``, ties given the mean of the ranks they span (``scipy.stats.rankdata``'s default)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    order = np.argsort(x, kind="mergesort")
    sx = x[order]
    new_group = np.r_[True, sx[1:] != sx[:-1]]
    group = np.cumsum(new_group) - 1
    starts = np.flatnonzero(new_group)
    counts = np.diff(np.r_[starts, len(x)])
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = (starts + (counts - 1) / 2.0 + 1.0)[group]
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation (Pearson's of the average ranks; scipy's ``spearmanr`` without loading
    scipy.stats, 1.3 s of a PPnet stage's start-up); None for fewer than 3 pairs, a constant or a non-finite
    input."""
    a, b = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if len(a) < 3 or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or np.all(a == a[0]) \
            or np.all(b == b[0]):
        return None
    ra, rb = average_ranks(a), average_ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    r = float(np.dot(ra, rb) / np.sqrt(np.dot(ra, ra) * np.dot(rb, rb)))
    return r if np.isfinite(r) else None



def _mean_or_none(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if len(x) else None


def evaluate_windows(model: Any, ws: WindowSet, factor: float = 1.0, threshold: float = 0.825,
                     gamma: float = 0.1, k: float = 0.5) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Next-pose errors of PPnet and of the constant-velocity model on ``ws`` scaled by ``factor``.

    Translation errors are divided by ``factor`` (reported in the units of ``ws``, metres for ground truth).
    Returns the summary and the per-window arrays (``trans_err``, ``rot_err``, ``cv_trans_err``,
    ``cv_rot_err``, ``u``, ``kept``, ``mean``).
    """
    if len(ws) == 0:
        raise DatasetError("no test windows to evaluate PPnet on")
    sw = scale_windows(ws, factor)
    mean, logvar = predict(model, sw.inputs)
    true = geo.vec_to_se3(sw.targets)
    te, re = _pose_errors(geo.vec_to_se3(mean), true)
    cte, cre = _pose_errors(constant_velocity(sw.inputs), true)
    te, cte = te / factor, cte / factor
    u = np.exp(logvar).sum(-1)
    kept = confidence(u) > threshold
    var = np.exp(logvar)
    sq = (sw.targets - mean) ** 2
    nll = 0.5 * (logvar + sq / var + math.log(2 * math.pi)).sum(-1)
    loss = gamma * logvar.sum(-1) + (np.sum(sq / var, -1) + 1e-12) ** k
    summary = {
        "factor": float(factor),
        "trans_err_m": float(np.mean(te)),
        "rot_err_deg": float(np.mean(re)),
        "trans_err_median_m": float(np.median(te)),
        "rot_err_median_deg": float(np.median(re)),
        "cv_trans_err_m": float(np.mean(cte)),
        "cv_rot_err_deg": float(np.mean(cre)),
        "cv_trans_err_median_m": float(np.median(cte)),
        "cv_rot_err_median_deg": float(np.median(cre)),
        "nll": float(np.mean(nll)),
        "loss": float(np.mean(loss)),
        "mean_uncertainty": float(np.mean(u)),
        "median_uncertainty": float(np.median(u)),
        "pass_rate": float(np.mean(kept)),
        "spearman_u_trans_err": spearman(u, te),
        "spearman_u_rot_err": spearman(u, re),
        "kept_trans_err_m": _mean_or_none(te[kept]),
        "rejected_trans_err_m": _mean_or_none(te[~kept]),
        "kept_rot_err_deg": _mean_or_none(re[kept]),
        "rejected_rot_err_deg": _mean_or_none(re[~kept]),
        "windows": len(ws),
    }
    arrays = {"trans_err": te, "rot_err": re, "cv_trans_err": cte, "cv_rot_err": cre, "u": u, "kept": kept,
              "mean": mean}
    return _finite(summary), arrays


def _finite(d: dict[str, Any]) -> dict[str, Any]:
    """NaN/inf (e.g. an overflowing NLL) become None, so that the metrics stay valid JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _scale_key(f: float) -> str:
    return "x" + f"{f:g}".replace(".", "_")


def evaluate_ppnet(model: Any, test: WindowSet, reference: float, train_params: TrainParams,
                   sys_scales: dict[str, float] | None = None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The metrics of a trained PPnet on metric ground-truth test windows.

    The top level is at ``reference`` (see :func:`~motionhint.ppnet.scales.reference_scale`), with
    per-sequence figures; ``scales`` holds the same figures at ``reference * eval_scales`` (keys ``x0_5``,
    ``x2``) and at each SSM-VO system's scale relative to metric ground truth (keys = system names).
    Translation errors are always in metres.
    """
    tp = train_params
    top, arrays = evaluate_windows(model, test, reference, tp.threshold, tp.gamma, tp.k)
    seqs = test.sequence_of()
    per_seq = {}
    for s in sorted(set(seqs.tolist())):
        m = seqs == s
        per_seq[s] = {
            "windows": int(m.sum()),
            "trans_err_m": float(np.mean(arrays["trans_err"][m])),
            "rot_err_deg": float(np.mean(arrays["rot_err"][m])),
            "cv_trans_err_m": float(np.mean(arrays["cv_trans_err"][m])),
            "cv_rot_err_deg": float(np.mean(arrays["cv_rot_err"][m])),
            "pass_rate": float(np.mean(arrays["kept"][m])),
        }
    scales: dict[str, Any] = {}
    for f in tp.eval_scales:
        scales[_scale_key(f)], _ = evaluate_windows(model, test, reference * f, tp.threshold, tp.gamma, tp.k)
        scales[_scale_key(f)]["relative_factor"] = float(f)
    for name, f in (sys_scales or {}).items():
        scales[name], _ = evaluate_windows(model, test, f, tp.threshold, tp.gamma, tp.k)
        scales[name]["relative_factor"] = float(f / reference)
    top["per_sequence"] = per_seq
    top["scales"] = scales
    top["reference_scale"] = float(reference)
    top["threshold"] = tp.threshold
    top["trans_err_vs_cv"] = top["trans_err_m"] / top["cv_trans_err_m"] if top["cv_trans_err_m"] else None
    return top, arrays
