"""Scale ranges: the scale augmentation's range and the reference scale of the evaluation.

    Each training window has all its translations (inputs and target) multiplied by one factor drawn
    uniformly from ``[lo, hi]``. Scaling commutes with the re-expression above, so it is applied to the
    6-vectors directly. The range is either given or ``auto``: with ``r_s = median_step_m(s) /
    train_median_step`` the ratio between the per-frame step that SSM-VO system ``s`` predicts on its
    training sequences (``metrics/pretrain/<s>.json``) and the median per-frame step of this variant's
    training poses, the range is ``[0.5 * min_s r_s, 2 * max_s r_s]``: it covers the scale of the poses that
    every system will feed PPnet in phase 3, with a factor-of-two margin on both sides.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

from motionhint.errors import DatasetError, FormatError, ParamsError
from motionhint.ppnet.params import VariantParams


__all__ = ["read_pretrain_metrics", "auto_scale_range", "resolve_scale_range", "system_scales", "reference_scale"]


def read_pretrain_metrics(directory: str | Path, systems: Sequence[str], required: bool = True) -> dict[str, dict]:
    """``{system: {"median_step_m": ..., "gt_median_step_m": ...}}`` from ``<directory>/<system>.json``.

    Missing files are errors when ``required``, else left out.
    """
    from motionhint.fileio import read_json

    out = {}
    for s in systems:
        path = Path(directory) / f"{s}.json"
        if not path.exists():
            if required:
                raise DatasetError("pre-training metrics not found (needed by scale_range: auto; run the "
                                   "pretrain stage)", path)
            continue
        data = read_json(path)
        entry = {}
        for key in ("median_step_m", "gt_median_step_m"):
            v = data.get(key) if isinstance(data, dict) else None
            if key == "gt_median_step_m" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise FormatError(f"'{key}' must be a positive number, got {v!r}", path)
            entry[key] = float(v)
        out[s] = entry
    return out


def auto_scale_range(system_steps: dict[str, float], train_step: float) -> tuple[float, float]:
    """``[0.5 * min_s r_s, 2 * max_s r_s]`` with ``r_s = system_steps[s] / train_step``."""
    if not system_steps:
        raise ParamsError("scale_range auto: no SSM-VO system to measure the scale of", "params.yaml")
    if not (train_step > 0 and math.isfinite(train_step)):
        raise DatasetError(f"scale_range auto: the training poses have no measurable step ({train_step})")
    ratios = [v / train_step for v in system_steps.values()]
    return 0.5 * min(ratios), 2.0 * max(ratios)


def resolve_scale_range(variant: VariantParams, train_step: float,
                        pretrain: dict[str, dict] | None) -> tuple[float, float] | None:
    """The scale range a variant trains with: None without scale augmentation, given, or ``auto``."""
    if not variant.scale_augmentation:
        return None
    if variant.scale_range == "auto":
        if not pretrain:
            raise ParamsError("scale_range auto needs the pre-training metrics (metrics/pretrain/*.json)",
                              "params.yaml")
        return auto_scale_range({s: m["median_step_m"] for s, m in pretrain.items()}, train_step)
    lo, hi = variant.scale_range
    return float(lo), float(hi)


def system_scales(pretrain: dict[str, dict] | None) -> dict[str, float]:
    """Per SSM-VO system, its scale relative to metric ground truth: ``median_step_m / gt_median_step_m``."""
    out = {}
    for s, m in (pretrain or {}).items():
        if "gt_median_step_m" in m:
            out[s] = m["median_step_m"] / m["gt_median_step_m"]
    return out


def reference_scale(train_step: float, test_step: float, scale_range: tuple[float, float] | None,
                    metric_training: bool) -> float:
    """The factor that brings metric ground-truth test windows to the scale PPnet was trained at.

    The training poses have median step ``train_step`` (metres when ``metric_training``, i.e. every source is
    ground truth; otherwise SLAM units, and the test windows are first brought to ``train_step`` by the ratio
    of median steps). Scale augmentation then centres the training scale on the geometric mean of its range.
    Test errors at this factor measure PPnet where it was trained; the other factors (``eval_scales`` times
    this one, and each SSM-VO system's own scale) show how it fares away from it.
    """
    base = 1.0 if metric_training else train_step / test_step
    if scale_range is not None:
        base *= math.sqrt(scale_range[0] * scale_range[1])
    return base
