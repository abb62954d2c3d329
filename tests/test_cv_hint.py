"""The constant-velocity hint (a row beyond the paper): labels, gating and the table that shows it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from motionhint.config import from_dict
from motionhint.errors import ParamsError
from motionhint.finetune.mlra import MLRA
from motionhint.finetune.objective import MotionHint
from motionhint.finetune.options import AblationConfig
from motionhint.finetune.pose_manager import PoseManager
from motionhint.finetune.pseudo_labels import CV_CONFIDENCE, constant_velocity_labels
from motionhint.finetune.vectors import MIRROR
from motionhint.reporting.tables import ADDITION_MARK, build_table, to_latex, to_markdown

H, W = 64, 64


def _motions(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = 0.02 * rng.standard_normal((n, 6))
    v[:, 2] += 1.0
    return v


def test_label_is_the_previous_motion():
    rel = _motions(2 * 19, 1).reshape(2, 19, 6)
    lab = constant_velocity_labels(rel)
    assert lab.dtype == np.float64 and lab.shape == (2, 6)
    np.testing.assert_array_equal(lab, rel[:, -1])
    with pytest.raises(ValueError, match=r"\[B, 19, 6\]"):
        constant_velocity_labels(rel[:, :18])


def test_params_accept_the_source_and_reject_others():
    row = from_dict(AblationConfig, {"system": "scdepth", "ppnet": "none", "label_source": "constant_velocity"},
                    "ablations.x")
    assert row.label_source == "constant_velocity" and row.motion_loss
    with pytest.raises(ParamsError, match="label_source"):
        from_dict(AblationConfig, {"system": "scdepth", "ppnet": "unpaired", "label_source": "cv"}, "ablations.x")


def test_every_full_window_pair_is_labelled_with_confidence_one(tmp_kitti):
    """Through the real loss hook of a real MonoDepth2: no PPnet needed, every pair whose 19-motion window is
    filled gets the stored motion before its target, mirrored for a flipped sample, at confidence 1."""
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system

    torch.set_num_threads(1)
    root = tmp_kitti({"00": 30}, size=(H, W))
    pm = PoseManager({(0, 2): 30})
    stored = _motions(29, 3)
    pm.set_motions(0, stored)                                    # entry k = stored[k - 1]
    row = AblationConfig(system="monodepth2", ppnet="unpaired", label_source="constant_velocity",
                         threshold=0.999)
    mh = MotionHint(row, pm, MLRA(samples=1000))
    label, conf, valid = mh.labels(np.zeros(4, np.int64), np.array([19, 20, 25, 29]))
    assert valid.tolist() == [False, True, True, True]
    np.testing.assert_allclose(label[1:], stored[[18, 23, 27]].astype(np.float32))   # entries 19, 24, 28
    assert conf[1:].tolist() == [CV_CONFIDENCE] * 3 and conf[0] == 0.0

    ds = TripletDataset(root, ["00"], H, W, augment=False)
    frames, flips = [5, 24, 24], [False, False, True]
    items = [ds[f - 1] for f in frames]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "images_aug", "K", "K_inv")}
    batch.update(sequence=torch.zeros(3, dtype=torch.long), frame=torch.tensor(frames), flip=torch.tensor(flips))
    torch.manual_seed(0)
    out = build_system("monodepth2", SystemConfig(height=H, width=W))(batch)
    # the predictions of the frame-24 samples equal their labels: entry 23 for 23 -> 24, entry 24 for 24 -> 25
    prev = torch.from_numpy(stored[[0, 22, 22]].astype(np.float32))
    nxt = torch.from_numpy(stored[[0, 23, 23]].astype(np.float32))
    prev[2], nxt[2] = prev[2] * torch.from_numpy(MIRROR), nxt[2] * torch.from_numpy(MIRROR)
    out.rel_prev, out.rel_next = prev.requires_grad_(True), nxt.requires_grad_(True)
    out.source_weights = torch.full((3, 2), 0.5)
    _, logs = mh.loss_hook(batch, out, 0)
    assert logs["valid_pairs"] == 4 and logs["labelled_pairs"] == 4 and logs["mean_confidence"] == 1.0
    assert logs["labelled_share"] == pytest.approx(2 / 3) and logs["loss_motion"] < 1e-6


def test_tables_show_the_addition_marked_and_unranked():
    m = lambda a: {"t_err_pct": 1.0, "r_err_deg_per_100m": 1.0, "ate_m": a}  # noqa: E731
    rows = ["monodepth2-baseline", "monodepth2-cv_hint", "monodepth2-unpaired"]
    measured = {"monodepth2-baseline": {"09": m(10.0)}, "monodepth2-cv_hint": {"09": m(5.0)},
                "monodepth2-unpaired": {"09": m(8.0)}}
    t = build_table("table3", rows, measured, ["09"])
    assert [r.key for r in t.rows] == ["monodepth2-baseline", "monodepth2-unpaired", "monodepth2-cv_hint"]
    cv = t.rows[-1]
    assert cv.added and cv.rank["09"] == [None, None, None] and cv.ate_change_pct["09"] == pytest.approx(-50.0)
    assert t.rows[1].rank["09"][2] == 1                        # the best ATE among the paper's rows
    assert [r.key for r in t.paper_rows] == ["monodepth2-baseline", "monodepth2-unpaired"]
    md = to_markdown(t)
    assert f"constant-velocity hint (no PPnet) {ADDITION_MARK}" in md and "row beyond the paper" in md
    assert "| 5.000 |" in md                                   # not bold: unranked
    assert "constant-velocity hint" in to_latex(t)


def test_params_and_dvc_list_the_rows():
    import yaml

    root = Path(__file__).resolve().parents[1]
    params = yaml.safe_load((root / "params.yaml").read_text())
    assert params["ablations"]["monodepth2-cv_hint"]["label_source"] == "constant_velocity"
    assert params["ablations"]["scdepth-cv_hint"]["label_source"] == "constant_velocity"
    assert "monodepth2-cv_hint" in params["report"]["tables"]["table3"]
    assert "scdepth-cv_hint" in params["report"]["tables"]["table2"]
