"""MLRA: multi-loss rebalancing of the original and the motion loss."""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["MLRA", "normalise_weights", "equalise_weights", "lambda_update", "lambda_at"]


def normalise_weights(w: Any) -> np.ndarray:
    """Rescale weights to sum to 1."""
    w = np.asarray(w, dtype=np.float64)
    return w / w.sum()


def equalise_weights(weights: Any, means: Any, normalise: bool = True) -> np.ndarray:
    """The first MLRA update: ``w_i <- (sum_j w_j L_j) * w_i / L_i``, normalised to sum 1 when ``normalise``
    (the authors' ``multilossmanager.py`` does not normalise).

    With equal starting weights every weighted loss ``w_i * L_i`` is then the same.
    """
    w = np.asarray(weights, dtype=np.float64)
    L = np.asarray(means, dtype=np.float64)
    total = float(np.sum(w * L))
    new = total * w / L
    return normalise_weights(new) if normalise else new


def lambda_update(weights: Any, means: Any, prev_means: Any, prev_total: float, lam: float,
                  normalise: bool = True) -> np.ndarray:
    """A periodic MLRA update: ``w_i <- w_i * clip(1 + lam * ((T / T_prev) * (L_i_prev / L_i) - 1), 0.5, 2)``,
    normalised to sum 1 when ``normalise``; ``T = sum_j w_j L_j`` with the weights before the update,
    ``T_prev`` the same sum with the weights set by the previous update and that period's means."""
    w = np.asarray(weights, dtype=np.float64)
    L = np.asarray(means, dtype=np.float64)
    Lp = np.asarray(prev_means, dtype=np.float64)
    total = float(np.sum(w * L))
    factor = np.clip(1.0 + lam * ((total / prev_total) * (Lp / L) - 1.0), 0.5, 2.0)
    return normalise_weights(w * factor) if normalise else w * factor


def lambda_at(epoch: int, start: float, slope: float = 0.0, end: float | None = None) -> float:
    """MLRA's lambda in ``epoch`` (0-based): ``max(start + slope * epoch, end)`` (no floor when ``end`` is None);
    the authors' scripts run ``start 1, slope -1, end -2``, i.e. 1, 0, -1, then -2 from the fourth epoch."""
    lam = float(start) + float(slope) * int(epoch)
    return lam if end is None else max(lam, float(end))


class MLRA:
    """Multi-Loss Rebalancing (Lee et al., ECCV 2020) as MotionHint uses it.

    ``observe(losses, n, epoch)`` records one batch's mean losses for ``n`` samples; once ``samples`` samples
    have been seen since the last update, the weights change: the first time by :func:`equalise_weights`, later
    (``mode="periodic"``) by :func:`lambda_update` with the lambda of the current epoch (:func:`lambda_at`:
    ``max(lam + lam_slope * epoch, lam_end)``). ``normalise=False`` leaves the weights as the rules give them
    (the authors' ``multilossmanager.py``); with ``True`` they are rescaled to sum 1 after every update.
    ``enabled=False`` keeps ``fixed`` weights forever. An update is skipped (and recorded as such) when a mean
    loss is not positive and finite: a loss that never occurred cannot be balanced.
    """

    def __init__(self, samples: int = 1250, mode: str = "once", lam: float = 1.0,
                 initial: Sequence[float] = (0.5, 0.5), enabled: bool = True,
                 fixed: Sequence[float] = (1.0, 1.0), lam_slope: float = 0.0, lam_end: float | None = None,
                 normalise: bool = True):
        if mode not in ("once", "periodic"):
            raise ValueError(f"MLRA: mode must be 'once' or 'periodic', got {mode!r}")
        if samples < 1:
            raise ValueError("MLRA: samples must be >= 1")
        self.samples = int(samples)
        self.mode = mode
        self.lam = float(lam)
        self.lam_slope = float(lam_slope)
        self.lam_end = None if lam_end is None else float(lam_end)
        self.normalise = bool(normalise)
        self.enabled = bool(enabled)
        self.weights = np.asarray(initial if enabled else fixed, dtype=np.float64).copy()
        self.n = len(self.weights)
        self._sum = np.zeros(self.n)
        self._counts = np.zeros(self.n, dtype=np.int64)   # samples behind each loss's sum
        self._count = 0                                   # samples of the period
        self._seen = 0
        self.updates = 0
        self.prev_means: np.ndarray | None = None
        self.prev_total: float | None = None
        self.history: list[dict[str, Any]] = []

    def observe(self, losses: Sequence[float], n: int | Sequence[int] = 1, epoch: int = 0) -> bool:
        """Record a batch's mean losses; returns True when the weights changed.

        ``n``: the number of samples each mean is over, one count for all or one per loss (a loss defined on
        only some samples, like the motion loss, is averaged over those). The period counts the samples of
        the first loss. ``epoch`` (0-based) selects the lambda of a periodic update.
        """
        losses = np.asarray(losses, dtype=np.float64)
        if losses.shape != (self.n,):
            raise ValueError(f"MLRA.observe: expected {self.n} losses, got {list(losses.shape)}")
        counts = np.broadcast_to(np.asarray(n, dtype=np.int64), (self.n,))
        self._seen += int(counts[0])
        if not self.enabled:
            return False
        self._sum += np.where(counts > 0, losses, 0.0) * counts
        self._counts += counts
        self._count += int(counts[0])
        if self._count < self.samples:
            return False
        if self.mode == "once" and self.updates > 0:
            self._reset()
            return False
        with np.errstate(invalid="ignore", divide="ignore"):
            means = np.where(self._counts > 0, self._sum / np.maximum(self._counts, 1), np.nan)
        self._reset()
        lam = lambda_at(epoch, self.lam, self.lam_slope, self.lam_end)
        event: dict[str, Any] = {"samples_seen": self._seen, "epoch": int(epoch), "lambda": lam,
                                 "means": [float(v) if math.isfinite(v) else None for v in means],
                                 "before": self.weights.tolist()}
        if not np.all(np.isfinite(means)) or np.any(means <= 0):
            event.update(after=self.weights.tolist(), skipped="a loss did not occur in the period or is not positive")
            self.history.append(event)
            return False
        if self.updates == 0:
            new = equalise_weights(self.weights, means, self.normalise)
        elif self.prev_total is not None and self.prev_total > 0 and self.prev_means is not None:
            new = lambda_update(self.weights, means, self.prev_means, self.prev_total, lam, self.normalise)
        else:  # pragma: no cover - prev_total is positive after a successful update
            new = self.weights.copy()
        self.weights = new
        self.prev_means = means
        self.prev_total = float(np.sum(new * means))
        self.updates += 1
        event["after"] = new.tolist()
        self.history.append(event)
        return True

    def _reset(self) -> None:
        self._sum[:] = 0.0
        self._counts[:] = 0
        self._count = 0

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights.tolist(), "sum": self._sum.tolist(), "count": self._count,
                "counts": self._counts.tolist(),
                "seen": self._seen, "updates": self.updates,
                "prev_means": None if self.prev_means is None else self.prev_means.tolist(),
                "prev_total": self.prev_total, "history": list(self.history)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.weights = np.asarray(state["weights"], dtype=np.float64)
        self._sum = np.asarray(state["sum"], dtype=np.float64)
        self._count = int(state["count"])
        self._counts = np.asarray(state.get("counts", [self._count] * self.n), dtype=np.int64)
        self._seen = int(state["seen"])
        self.updates = int(state["updates"])
        self.prev_means = None if state["prev_means"] is None else np.asarray(state["prev_means"], np.float64)
        self.prev_total = state["prev_total"]
        self.history = list(state["history"])
