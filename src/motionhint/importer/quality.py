"""A sequence's metrics and the quality gate (pure logic, no I/O).

* **metrics** of a sequence from per-segment alignments (:func:`combine_segment_metrics`), since maps with
  different scales cannot share one similarity transform;
* the **quality gate** (:func:`quality_gate`): which sequences are kept, and the reason for every drop.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from motionhint.importer.params import QualityParams
from motionhint.importer.segments import ImportResult

__all__ = ["QualityDecision", "combine_segment_metrics", "is_excluded", "quality_gate", "segment_path_length"]

# ----------------------------------------------------------------------------------------------------------
# metrics and the quality gate
# ----------------------------------------------------------------------------------------------------------

def segment_path_length(poses: np.ndarray) -> float:
    """Length of the path through the positions of ``poses[N, 4, 4]``."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))


_COMBINED = ("t_err_pct", "r_err_deg_per_100m", "ate_m")


def combine_segment_metrics(per_segment: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """Length-weighted means of per-segment ``t_err_pct``, ``r_err_deg_per_100m`` and ``ate_m``.

    Each entry holds ``length_m`` (ground-truth path length of the segment) and the metrics; a metric that
    is missing, None or NaN in a segment (e.g. t_err of a segment shorter than the shortest evaluation
    length) is left out of that metric's mean. A metric no segment has is None.
    """
    out: dict[str, float | None] = {}
    for key in _COMBINED:
        num = den = 0.0
        for s in per_segment:
            val, w = s.get(key), float(s.get("length_m", 0.0))
            if val is None or not math.isfinite(float(val)) or w <= 0:
                continue
            num += w * float(val)
            den += w
        out[key] = num / den if den > 0 else None
    out["length_m"] = float(sum(float(s.get("length_m", 0.0)) for s in per_segment))
    return out


def is_excluded(exclude: Sequence[str], source: str, seq: str) -> str | None:
    """The exclude entry that removes ``seq`` of ``source`` (``"NN"`` or ``"source/NN"``), or None."""
    for e in exclude:
        if e == seq or e == f"{source}/{seq}":
            return e
    return None


@dataclass
class QualityDecision:
    kept: bool
    reasons: list[str] = dataclasses.field(default_factory=list)

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "passed the quality gate"


def quality_gate(result: ImportResult | None, quality: QualityParams, source: str, seq: str, *,
                 n_stamps: int = 0, n_unmatched: int = 0, t_err_pct: float | None = None,
                 t_err_is_ground_truth: bool = False, missing: bool = False) -> QualityDecision:
    """Keep or drop one sequence; every failed check adds its reason.

    ``t_err_pct`` counts only when it comes from the dataset's ground truth (``t_err_is_ground_truth``):
    diagnostic poses of sequences without public ground truth are reported, never used to choose data.
    """
    reasons: list[str] = []
    entry = is_excluded(quality.exclude, source, seq)
    if entry is not None:
        reasons.append(f"excluded by trajectories.quality.exclude ({entry!r})")
    if missing:
        reasons.append("no trajectory file")
        return QualityDecision(False, reasons)
    if result is None:
        reasons.append("nothing imported")
        return QualityDecision(False, reasons)
    if not result.segments:
        longest = max((d["frames"][1] - d["frames"][0] + 1 for d in result.dropped_segments), default=0)
        reasons.append(f"no segment of at least {quality.min_segment_frames} frames (longest: {longest})")
    elif result.coverage < quality.min_coverage:
        reasons.append(f"coverage {result.coverage:.3f} < min_coverage {quality.min_coverage}")
    if n_stamps > 0 and n_unmatched / n_stamps > quality.max_unmatched_fraction:
        reasons.append(f"{n_unmatched} of {n_stamps} timestamps match no frame "
                       f"({n_unmatched / n_stamps:.3f} > max_unmatched_fraction {quality.max_unmatched_fraction})")
    if (t_err_is_ground_truth and quality.max_t_err_pct is not None and t_err_pct is not None
            and t_err_pct > quality.max_t_err_pct):
        reasons.append(f"t_err {t_err_pct:.3f}% > max_t_err_pct {quality.max_t_err_pct}")
    return QualityDecision(not reasons, reasons)
