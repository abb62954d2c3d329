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
           "trajectory_comparison_figure", "training_curves_figure", "predicted_positions", "prediction_figure",
           "forest_figure", "gain_scatter_figure"]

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
# The verdict over seeds: a forest plot of the paired changes, and the gain against the labels' accuracy
# --------------------------------------------------------------------------------------------------------------

SYSTEM_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")
CV_COLOR = "#ff7f0e"


def forest_figure(panels: Sequence[tuple[str, Sequence[Mapping[str, Any]]]], title: str = "",
                  xlabel: str = "paired change of the summed ATE (%)") -> Any:
    """One panel per ``(heading, entries)``; an entry is ``{"label", "system", "mean", "lo", "hi", "n", "cv"}``
    (``lo`` / ``hi`` None: one seed, a hollow point without an interval; ``cv``: the constant-velocity hint row,
    drawn as an orange diamond). Rows are grouped by system (top to bottom in order of appearance), the verdict's
    zero line is marked, and each row's right margin says ``mean [lo, hi], n`` and a ``verdict`` of lower / higher."""
    n_rows = max([len(e) for _, e in panels] + [1])
    fig = new_figure(7.2 * max(len(panels), 1), 0.9 + 0.36 * (n_rows + 2), dpi=110)
    axes = fig.subplots(1, max(len(panels), 1), squeeze=False)[0]
    legend: dict[str, Any] = {}
    for ax, (heading, entries) in zip(axes, panels):
        systems = list(dict.fromkeys(e["system"] for e in entries))
        colors = {s: SYSTEM_COLORS[i % len(SYSTEM_COLORS)] for i, s in enumerate(systems)}
        ys, labels, y = [], [], 0.0
        for system in systems:
            for e in (x for x in entries if x["system"] == system):
                ys.append((y, e))
                labels.append(e["label"])
                y -= 1.0
            y -= 0.6                                          # a gap between the systems
        for yy, e in ys:
            color = CV_COLOR if e.get("cv") else colors[e["system"]]
            marker = "D" if e.get("cv") else "o"
            if e.get("lo") is not None and e.get("hi") is not None:
                ax.errorbar([e["mean"]], [yy], xerr=[[e["mean"] - e["lo"]], [e["hi"] - e["mean"]]],
                            fmt=marker, color=color, ms=6, capsize=3, lw=1.6)
            elif e.get("mean") is not None:
                ax.plot([e["mean"]], [yy], marker, mfc="white", mec=color, ms=6)
            if e.get("mean") is not None:
                text = f"{e['mean']:+.1f}" + ("" if e.get("lo") is None else f" [{e['lo']:+.1f}, {e['hi']:+.1f}]") \
                    + f"  n={e.get('n', 1)}" + (f"  {e['verdict']}" if e.get("verdict") in ("lower", "higher") else "")
                ax.annotate(text, (1.0, yy), xycoords=("axes fraction", "data"), xytext=(4, 0),
                            textcoords="offset points", va="center", fontsize=7, color="#333333")
        ax.axvline(0.0, color="#222222", lw=1.0, ls="--", zorder=0)
        ax.margins(x=0.08)
        ax.set_yticks([yy for yy, _ in ys], labels, fontsize=8)
        for tick, (_, e) in zip(ax.get_yticklabels(), ys):
            tick.set_color(CV_COLOR if e.get("cv") else colors[e["system"]])
        if ys:
            ax.set_ylim(min(yy for yy, _ in ys) - 0.8, 0.8)
        ax.set_xlabel(xlabel, fontsize=9)
        ax.set_title(heading, fontsize=10)
        ax.grid(axis="x", alpha=0.3)
        for s in systems:
            legend.setdefault(s, ax.plot([], [], "o", color=colors[s], label=s)[0])
        if any(e.get("cv") for _, e in ys):
            legend.setdefault("cv", ax.plot([], [], "D", color=CV_COLOR, label="constant-velocity hint")[0])
        if any(e.get("lo") is None and e.get("mean") is not None for _, e in ys):
            legend.setdefault("one", ax.plot([], [], "o", mfc="white", mec="#555555",
                                             label="one seed (no interval)")[0])
    if legend:
        fig.legend(handles=list(legend.values()), loc="outside lower center", ncol=len(legend), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def gain_scatter_figure(points: Sequence[Mapping[str, Any]], title: str = "") -> Any:
    """Every (row, seed) fine-tune: ``{"system", "ratio", "change", "cv"}``, its label / prediction error ratio
    (x; below 1 the labels are more accurate than the predictions they correct) against its paired ATE change
    (y; below 0 the fine-tune lowered the ATE against the same seed's baseline). Colour per system; the
    constant-velocity hint rows as triangles."""
    fig = new_figure(6.4, 4.8, dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    systems = list(dict.fromkeys(p["system"] for p in points))
    colors = {s: SYSTEM_COLORS[i % len(SYSTEM_COLORS)] for i, s in enumerate(systems)}
    for system in systems:
        for cv, marker, what in ((False, "o", "PPnet rows"), (True, "^", "constant-velocity hint")):
            sel = [p for p in points if p["system"] == system and bool(p.get("cv")) == cv]
            if sel:
                ax.scatter([p["ratio"] for p in sel], [p["change"] for p in sel], marker=marker, s=26,
                           color=colors[system], alpha=0.75, edgecolors="white", linewidths=0.5,
                           label=f"{system}, {what}")
    ax.axhline(0.0, color="#222222", lw=0.9, ls="--")
    ax.axvline(1.0, color="#222222", lw=0.9, ls=":")
    ax.set_xlabel("label / prediction error (translation RMSE ratio; < 1: labels better)", fontsize=9)
    ax.set_ylabel("paired change of the summed ATE (%)", fontsize=9)
    ax.grid(alpha=0.3)
    if points:
        ax.legend(loc="best", fontsize=7, framealpha=0.85)
    else:
        ax.text(0.5, 0.5, "no fine-tune recorded label diagnostics", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_title(title or "Gain against label accuracy, every (row, seed) fine-tune", fontsize=10)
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
