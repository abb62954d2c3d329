"""Figures (motionhint.plots): built without pyplot, written atomically."""

from __future__ import annotations

import numpy as np
import pytest

from motionhint import plots


def _line_labels(fig):
    return [ln.get_label() for ax in fig.axes for ln in ax.get_lines() if not ln.get_label().startswith("_")]


def test_trajectory_figure_draws_x_z(tmp_path):
    t = np.linspace(0, 2 * np.pi, 50)
    gt = np.zeros((50, 4, 4))
    gt[:] = np.eye(4)
    gt[:, 0, 3], gt[:, 1, 3], gt[:, 2, 3] = 10 * np.cos(t), 5.0, 10 * np.sin(t)
    pred = gt[:, :3, 3] * 1.05                          # positions [N, 3] are accepted as well
    fig = plots.trajectory_figure(gt, pred, "seq 09", extra={"other": gt[::2]})
    assert _line_labels(fig) == ["ground truth", "prediction", "other"]
    ax = fig.axes[0]
    x, y = ax.get_lines()[0].get_data()
    np.testing.assert_allclose(x, gt[:, 0, 3])
    np.testing.assert_allclose(y, gt[:, 2, 3])          # z, not y, on the vertical axis
    assert ax.get_xlabel() == "x (m)" and ax.get_ylabel() == "z (m)" and ax.get_title() == "seq 09"
    out = plots.save_figure(fig, tmp_path / "sub" / "traj.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["traj.png"]     # no temporary file left
    with pytest.raises(ValueError, match="expected poses"):
        plots.trajectory_figure(np.zeros((5, 2)), pred)


def test_segment_error_figure_skips_empty_lengths(tmp_path):
    a = {"100": {"t_err_pct": 2.0, "r_err_deg_per_100m": 1.0}, "200": {"t_err_pct": 1.5, "r_err_deg_per_100m": 0.8},
         "300": {"t_err_pct": None, "r_err_deg_per_100m": None}}
    b = {"100": {"t_err_pct": None, "r_err_deg_per_100m": None}}
    fig = plots.segment_error_figure([("run a", a), ("run b", b)], "errors")
    ax_t, ax_r = fig.axes
    lines = ax_t.get_lines()
    assert len(lines) == 1 and lines[0].get_label() == "run a"
    np.testing.assert_allclose(lines[0].get_data()[0], [100, 200])
    np.testing.assert_allclose(ax_r.get_lines()[0].get_data()[1], [1.0, 0.8])
    plots.save_figure(plots.segment_error_figure(a), tmp_path / "e.svg")
    assert (tmp_path / "e.svg").read_text().lstrip().startswith("<?xml")


def test_figures_leave_global_matplotlib_state_alone(tmp_path):
    import matplotlib as mpl

    before = dict(mpl.rcParams)
    plots.save_figure(plots.trajectory_figure(np.zeros((3, 3)), np.ones((3, 3))), tmp_path / "t.png")
    after = dict(mpl.rcParams)
    assert {k for k in before if before[k] != after[k]} <= {"backend"}


def test_forest_figure_draws_each_interval_and_zero(tmp_path):
    entries = [{"label": "A", "system": "MonoDepth2", "mean": -10.0, "lo": -15.0, "hi": -5.0, "n": 5,
                "verdict": "lower"},
               {"label": "cv", "system": "MonoDepth2", "mean": 2.0, "lo": -3.0, "hi": 7.0, "n": 5, "cv": True},
               {"label": "B", "system": "SC-Depth", "mean": 4.0, "lo": None, "hi": None, "n": 1}]
    fig = plots.forest_figure([("against the baseline", entries), ("against cv", entries[:1])], "t")
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["A", "cv", "B"]
    # the error bars span [lo, hi]; zero is marked by a vertical line
    segs = [c.get_segments()[0] for c in ax.collections if hasattr(c, "get_segments") and c.get_segments()]
    spans = sorted((float(s[0][0]), float(s[1][0])) for s in segs)
    assert spans == [(-15.0, -5.0), (-3.0, 7.0)]
    assert any(np.allclose(ln.get_xdata(), 0.0) for ln in ax.get_lines())
    texts = [t.get_text() for t in ax.texts]
    assert "-10.0 [-15.0, -5.0]  n=5  lower" in texts and "+4.0  n=1" in texts
    assert {t.get_text() for t in fig.legends[0].get_texts()} == {"MonoDepth2", "SC-Depth", "constant-velocity hint",
                                                                 "one seed (no interval)"}
    assert plots.save_figure(fig, tmp_path / "f.png").stat().st_size > 1000
    assert plots.save_figure(plots.forest_figure([]), tmp_path / "none.png").stat().st_size > 500   # no row


def test_gain_scatter_places_every_fine_tune(tmp_path):
    pts = [{"system": "MonoDepth2", "ratio": 0.9, "change": -20.0}, {"system": "MonoDepth2", "ratio": 1.1,
           "change": 5.0}, {"system": "SC-Depth", "ratio": 1.0, "change": 3.0, "cv": True}]
    fig = plots.gain_scatter_figure(pts)
    offsets = np.concatenate([c.get_offsets() for c in fig.axes[0].collections])
    np.testing.assert_allclose(sorted(map(tuple, offsets)), [(0.9, -20.0), (1.0, 3.0), (1.1, 5.0)])
    assert plots.save_figure(plots.gain_scatter_figure([]), tmp_path / "empty.png").stat().st_size > 1000
