"""``evaluate``'s params section: the odometry evaluation and ``evaluate.depth``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from motionhint.config import require
from motionhint.evaluation.odometry import DEFAULT_SEGMENT_LENGTHS, Align

__all__ = ["DepthParams", "EvaluateParams"]


@dataclass
class DepthParams:
    """``evaluate.depth``: the Eigen / MonoDepth2 depth evaluation."""

    min_depth: float = 1e-3         # metres; ground truth outside (min_depth, max_depth) is ignored
    max_depth: float = 80.0         # metres; predictions are clamped to [min_depth, max_depth]
    median_scaling: bool = True     # per-image scale median(gt) / median(pred) (monocular models)

    def validate(self, where: str) -> None:
        require(self.min_depth > 0, f"{where}.min_depth", "must be > 0")
        require(self.max_depth > self.min_depth, f"{where}.max_depth", "must be > min_depth")


@dataclass
class EvaluateParams:
    """``evaluate``: KITTI odometry metrics on the test sequences."""

    align: Align = "7dof"
    segment_lengths: list[float] = field(default_factory=lambda: list(DEFAULT_SEGMENT_LENGTHS))
    step_size: int = 10
    depth: DepthParams = field(default_factory=DepthParams)

    def validate(self, where: str) -> None:
        require(len(self.segment_lengths) > 0, f"{where}.segment_lengths", "must not be empty")
        require(all(L > 0 and math.isfinite(L) for L in self.segment_lengths), f"{where}.segment_lengths",
                "every length must be a finite number > 0")
        require(len(set(self.segment_lengths)) == len(self.segment_lengths), f"{where}.segment_lengths",
                "lengths must be distinct")
        require(self.step_size >= 1, f"{where}.step_size", "must be >= 1")
