"""Figures: plain functions that build matplotlib figures, and :func:`save_figure` to write them.

Figures are ``matplotlib.figure.Figure`` objects made without pyplot (no global figure state, no GUI
backend; safe in stage scripts and tests).

Trajectories are drawn with matplotlib directly rather than with ``evo.tools.plot.traj``: for a 2-D x-z
view that function is one ``ax.plot`` call, while importing ``evo.tools.plot`` costs 2-4 s on the reference
machine (seaborn, pandas), switches the matplotlib backend, restyles matplotlib globally through seaborn
and writes ``~/.evo/settings.json`` on first use -- side effects a stage should not have.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["new_figure", "save_figure", "trajectory_figure", "segment_error_figure",
           "trajectory_comparison_figure", "training_curves_figure", "predicted_positions", "prediction_figure"]

GT_COLOR = "#222222"
PRED_COLOR = "#d62728"


def new_figure(width: float = 6.0, height: float = 6.0, dpi: int = 100) -> Any:
    """An empty figure with an Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: str | Path, dpi: int | None = None) -> Path:
    """Write ``fig`` atomically; the format follows the suffix of ``path`` (png, pdf, svg)."""
    from motionhint.fileio import atomic_path

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, dpi=dpi, metadata={"Software": None} if fmt == "png" else None)
    return path


def _as_positions(x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 3 and a.shape[1:] in ((4, 4), (3, 4)):
        return a[:, :3, 3]
    if a.ndim == 2 and a.shape[1] == 3:
        return a
    raise ValueError(f"expected poses [N, 4, 4] or positions [N, 3], got {list(a.shape)}")


def trajectory_figure(gt: Any, pred: Any, title: str = "", labels: tuple[str, str] = ("ground truth", "prediction"),
                      extra: Mapping[str, Any] | None = None, size: float = 6.0) -> Any:
    """Bird's-eye view (x right, z forward; KITTI camera axes) of aligned trajectories.

    ``gt`` and ``pred`` are poses ``[N, 4, 4]`` or positions ``[N, 3]`` in the same (aligned) frame;
    ``extra`` maps more labels to trajectories drawn in the same axes. Start points are marked.
    """
    fig = new_figure(size, size)
    ax = fig.add_subplot(111)
    series = [(labels[0], gt, GT_COLOR, "--"), (labels[1], pred, PRED_COLOR, "-")]
    palette = ["#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#ff7f0e"]
    for i, (name, traj) in enumerate((extra or {}).items()):
        series.append((name, traj, palette[i % len(palette)], "-"))
    for name, traj, color, style in series:
        xyz = _as_positions(traj)
        if len(xyz) == 0:
            continue
        ax.plot(xyz[:, 0], xyz[:, 2], style, color=color, label=name, linewidth=1.5)
        ax.plot(xyz[0, 0], xyz[0, 2], "o", color=color, markersize=4)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return fig


PerLength = Mapping[str, Mapping[str, Any]]


def segment_error_figure(per_length: PerLength | Sequence[tuple[str, PerLength]], title: str = "") -> Any:
    """Translation (%) and rotation (deg/100 m) errors against segment length.

    ``per_length`` is the ``per_length`` record of one evaluation (``{"100": {"t_err_pct": .., ...}}``) or a
    list of ``(label, per_length)`` to compare several runs; lengths without segments are left out.
    """
    runs = [("", per_length)] if isinstance(per_length, Mapping) else list(per_length)
    fig = new_figure(9.0, 3.6)
    ax_t, ax_r = fig.subplots(1, 2)
    for label, rec in runs:
        pts = sorted((float(k), v) for k, v in rec.items()
                     if _finite(v.get("t_err_pct")) and _finite(v.get("r_err_deg_per_100m")))
        if not pts:
            continue
        L = [k for k, _ in pts]
        t = [v["t_err_pct"] for _, v in pts]
        r = [v["r_err_deg_per_100m"] for _, v in pts]
        ax_t.plot(L, t, "s-", label=label or None)
        ax_r.plot(L, r, "s-", label=label or None)
    ax_t.set_xlabel("path length (m)")
    ax_t.set_ylabel("translation error (%)")
    ax_r.set_xlabel("path length (m)")
    ax_r.set_ylabel("rotation error (deg/100 m)")
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
        ax.set_ylim(bottom=0)
        if any(label for label, _ in runs):
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _error_colored(ax: Any, xz: np.ndarray, err: np.ndarray, vmax: float, cmap: str = "jet") -> Any:
    """An x-z path drawn as segments coloured by a per-frame error (evo's ``traj_colormap`` look)."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    pts = xz.reshape(-1, 1, 2)
    segs = np.concatenate([pts[:-1], pts[1:]], axis=1)
    lc = LineCollection(segs, cmap=cmap, norm=Normalize(0.0, max(vmax, 1e-9)), linewidths=2.0)
    lc.set_array(0.5 * (err[:-1] + err[1:]))
    ax.add_collection(lc)
    ax.autoscale()
    return lc


def trajectory_comparison_figure(rows: Sequence[Mapping[str, Any]], title: str = "") -> Any:
    """The paper's Fig. 1: per row (a system on a sequence) the ground truth, the baseline and MotionHint in
    bird's-eye view, then each prediction's path coloured by its absolute position error (after alignment).

    Each row: ``{"name": str, "gt": [N,3], "preds": {label: [N,3]}, "errors": {label: [N]}}`` (aligned).
    """
    n = max(len(rows), 1)
    ncol = 1 + max((len(r["preds"]) for r in rows), default=1)
    fig = new_figure(4.0 * ncol, 3.8 * n)
    axes = fig.subplots(n, ncol, squeeze=False)
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    for i, row in enumerate(rows):
        gt = np.asarray(row["gt"])
        ax = axes[i][0]
        ax.plot(gt[:, 0], gt[:, 2], color=GT_COLOR, lw=2.0, label="ground truth")
        for c, (label, p) in zip(colors, row["preds"].items()):
            p = np.asarray(p)
            ax.plot(p[:, 0], p[:, 2], color=c, lw=1.3, label=label)
        ax.set_title(row["name"], fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7, loc="best")
        vmax = max((float(np.max(e)) for e in row["errors"].values() if len(e)), default=1.0)
        for j, (label, p) in enumerate(row["preds"].items(), start=1):
            ax = axes[i][j]
            p = np.asarray(p)
            err = np.asarray(row["errors"][label])
            ax.plot(gt[:, 0], gt[:, 2], color="#999999", lw=1.0, ls="--")
            lc = _error_colored(ax, p[:, [0, 2]], err, vmax)
            rmse = float(np.sqrt(np.mean(err ** 2))) if len(err) else float("nan")
            ax.set_title(f"{label}: APE (ATE {rmse:.2f} m)", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (m)")
            fig.colorbar(lc, ax=ax, shrink=0.8, label="position error (m)")
    if title:
        fig.suptitle(title)
    return fig


def training_curves_figure(curves: Mapping[str, Mapping[str, Sequence[float]]], title: str = "",
                           keys: Sequence[str] = ("loss_origin", "loss_motion", "w_motion", "labelled_share")) -> Any:
    """Fine-tuning curves per ablation: ``curves[ablation] = {"step": [...], key: [...]}`` (None = no value)."""
    fig = new_figure(4.0 * len(keys), 3.4)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    names = {"loss_origin": "original loss", "loss_motion": "motion loss", "w_motion": "MLRA weight of the "
             "motion loss", "labelled_share": "share of samples with a motion loss"}
    for ax, key in zip(axes, keys):
        for name, c in curves.items():
            steps = np.asarray(c.get("step", []), dtype=float)
            vals = np.asarray([np.nan if v is None else v for v in c.get(key, [])], dtype=float)
            if len(vals) and len(steps) == len(vals) and np.isfinite(vals).any():
                ax.plot(steps, vals, lw=1.0, label=name)
        ax.set_title(names.get(key, key), fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5), fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


# --------------------------------------------------------------------------------------------------------------
# PPnet's predictions (like the paper's Fig. 4)
# --------------------------------------------------------------------------------------------------------------

def predicted_positions(ws: Any, mean: np.ndarray, factor: float) -> np.ndarray:
    """World positions ``[W, 3]`` of PPnet's next-pose predictions made on windows scaled by ``factor``.

    ``ws`` is a :class:`motionhint.ppnet.windows.WindowSet` (only its ``refs`` are read).
    """
    t_ref = mean[:, :3] / factor
    return np.einsum("wij,wj->wi", ws.refs[:, :3, :3], t_ref) + ws.refs[:, :3, 3]


def prediction_figure(gt_positions: np.ndarray, pred_positions: np.ndarray, u: np.ndarray,
                      title: str = "") -> Any:
    """GT path (black, top view x-z) with predicted next positions coloured by uncertainty (redder = larger)."""
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 6.0), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(gt_positions[:, 0], gt_positions[:, 2], color="black", lw=0.6, label="ground truth", zorder=3)
    u = np.asarray(u, dtype=np.float64)
    pos = u[u > 0]
    norm = LogNorm(vmin=pos.min(), vmax=max(pos.max(), pos.min() * 1.0001)) if len(pos) == len(u) and len(u) \
        else Normalize()
    order = np.argsort(u)       # the most uncertain points on top
    sc = ax.scatter(pred_positions[order, 0], pred_positions[order, 2], c=u[order], cmap="RdYlBu_r", norm=norm,
                    s=5, linewidths=0, zorder=2, label="PPnet next position")
    fig.colorbar(sc, ax=ax, label="uncertainty u = sum exp(logvar)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
