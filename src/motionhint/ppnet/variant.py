"""A whole PPnet variant: read its training poses, train, evaluate, draw the figure (what the ppnet stage
runs; nothing is written here).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from motionhint.errors import DatasetError, ParamsError
from motionhint.plots import predicted_positions, prediction_figure
from motionhint.ppnet.data import GROUND_TRUTH, load_segments
from motionhint.ppnet.evaluate import evaluate_ppnet
from motionhint.ppnet.labels import centralize_mode
from motionhint.ppnet.params import PPnetParams, SetupEntry
from motionhint.ppnet.scales import read_pretrain_metrics, reference_scale, resolve_scale_range, system_scales
from motionhint.ppnet.train import train_ppnet
from motionhint.ppnet.windows import make_windows, median_step, split_windows


__all__ = ["VariantResult", "run_variant"]


@dataclass
class VariantResult:
    model: Any
    info: dict[str, Any]             # what ppnet.json holds
    metrics: dict[str, Any]          # what metrics/ppnet/<variant>.json holds
    figure: Any                      # matplotlib Figure
    history: list[dict[str, float]]
    skipped: list[str]


def run_variant(name: str, params: PPnetParams, seed: int, dataset_root: str | Path,
                test_sequences: Sequence[str], trajectories_root: str | Path = "data/trajectories",
                pretrain_dir: str | Path = "metrics/pretrain", progress: bool | None = None,
                on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> VariantResult:
    """Train and evaluate PPnet variant ``name``; nothing is written (the caller writes the results)."""
    if name not in params.variants:
        raise ParamsError(f"ppnet.variants: no variant '{name}' (known: {', '.join(sorted(params.variants))})",
                          "params.yaml")
    variant = params.variants[name]
    mp, tp = params.model, params.train
    segments, skipped = load_segments(variant.setup, dataset_root, trajectories_root)
    windows = make_windows(segments, mp.seq_len, variant.centralize)
    if len(windows) == 0:
        srcs = ", ".join(f"{e.source}: {' '.join(e.sequences)}" for e in variant.setup)
        raise DatasetError(f"ppnet variant '{name}': no training windows of {mp.seq_len + 1} consecutive frames "
                           f"in {srcs}" + (f" ({len(skipped)} sequences skipped)" if skipped else ""))
    train_step = median_step(segments)
    need_pretrain = variant.scale_augmentation and variant.scale_range == "auto"
    pretrain = read_pretrain_metrics(pretrain_dir, tp.auto_systems, required=need_pretrain)
    scale_range = resolve_scale_range(variant, train_step, pretrain)
    train_idx, val_idx = split_windows(windows, tp.val_every, tp.val_block)
    result = train_ppnet(windows.subset(train_idx), windows.subset(val_idx), mp, tp, scale_range, seed,
                         progress, on_epoch)

    test_segments, test_skipped = load_segments([SetupEntry(GROUND_TRUTH, list(test_sequences))], dataset_root)
    skipped += test_skipped
    test = make_windows(test_segments, mp.seq_len, variant.centralize)
    if len(test) == 0:
        raise DatasetError(f"no ground-truth test windows in sequences {', '.join(test_sequences)} under "
                           f"{dataset_root}")
    test_step = median_step(test_segments)
    metric = all(e.source == GROUND_TRUTH for e in variant.setup)
    ref = reference_scale(train_step, test_step, scale_range, metric)
    metrics, arrays = evaluate_ppnet(result.model, test, ref, tp, system_scales(pretrain))

    fig_seq = tp.figure_sequence
    seg_ids = [i for i, s in enumerate(test.sequences) if s == fig_seq]
    if not seg_ids:
        raise ParamsError(f"ppnet.train.figure_sequence: '{fig_seq}' is not among the test sequences with "
                          f"ground truth ({', '.join(test.sequences)})", "params.yaml")
    mask = np.isin(test.group, seg_ids)
    gt_pos = test_segments[seg_ids[0]].poses[:, :3, 3]
    pred_pos = predicted_positions(test.subset(np.flatnonzero(mask)), arrays["mean"][mask], ref)
    figure = prediction_figure(
        gt_pos, pred_pos, arrays["u"][mask],
        f"PPnet '{name}', sequence {fig_seq} (inputs x{ref:.3g})\nmean next-position error "
        f"{np.mean(arrays['trans_err'][mask]):.3f} m, constant velocity {np.mean(arrays['cv_trans_err'][mask]):.3f} m")

    info = {
        "variant": name,
        "centralize": variant.centralize,
        "centralize_mode": centralize_mode(variant.centralize),
        "scale_augmentation": variant.scale_augmentation,
        "scale_range_used": None if scale_range is None else list(scale_range),
        "threshold": tp.threshold,
        "train_median_step": train_step,
        "best_epoch": result.best_epoch,
        "input": "6-vectors [tx,ty,tz,rx,ry,rz] of T_{ref<-frame}; ref = index centre_index of the window",
    }
    metrics.update({
        "variant": name,
        "centralize": variant.centralize,
        "scale_augmentation": variant.scale_augmentation,
        "input_norm": mp.input_norm,
        "residual": mp.residual,
        "features": mp.features,
        "scale_range": variant.scale_range if isinstance(variant.scale_range, str) else list(variant.scale_range),
        "scale_range_used": info["scale_range_used"],
        "system_scales": system_scales(pretrain),
        "train_windows": int(len(train_idx)),
        "val_windows": int(len(val_idx)),
        "train_median_step": train_step,
        "test_median_step_m": test_step,
        "best_epoch": result.best_epoch,
        "best_val_loss": result.best_val_loss,
        "epochs": tp.epochs,
        "train_seconds": result.seconds,
        "skipped": skipped,
    })
    return VariantResult(result.model, info, metrics, figure, result.history, skipped)
