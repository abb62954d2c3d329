"""Label diagnostics: the pseudo labels' and the predictions' errors against the ground truth after scale
alignment, streamed over a fine-tune (pure numerics, and through the real loss hook / step callback)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionhint import geometry as geo
from motionhint.finetune.diagnostics import (
    DIAG_FIELDS, LabelDiagnostics, diagnostics_from_sums, ground_truth_steps, rotation_errors_deg,
)


def _steps(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = np.zeros((n, 6))
    v[:, 2] = 1.0 + 0.2 * rng.standard_normal(n)
    v[:, :2] = 0.05 * rng.standard_normal((n, 2))
    v[:, 3:] = 0.01 * rng.standard_normal((n, 3))
    return v


def _direct(seqs, lab, prd, tru):
    """The definition, written out with explicit per-sequence least squares and per-pair norms."""
    err_p, err_l, err_own = [], [], []
    for q in np.unique(seqs):
        m = seqs == q
        p, l, g = prd[m, :3], lab[m, :3], tru[m, :3]
        s = np.sum(p * g) / np.sum(p * p)
        s_own = np.sum(l * g) / np.sum(l * l)
        err_p += list(np.linalg.norm(s * p - g, axis=1) ** 2)
        err_l += list(np.linalg.norm(s * l - g, axis=1) ** 2)
        err_own += list(np.linalg.norm(s_own * l - g, axis=1) ** 2)
    ang = lambda a, b: np.degrees([geo.rotation_angle(geo.axis_angle_to_matrix(x[3:]).T  # noqa: E731
                                                      @ geo.axis_angle_to_matrix(y[3:])) for x, y in zip(a, b)])
    return {"pred_t_rmse_m": math.sqrt(np.mean(err_p)), "label_t_rmse_m": math.sqrt(np.mean(err_l)),
            "label_t_rmse_own_scale_m": math.sqrt(np.mean(err_own)),
            "pred_r_mean_deg": float(np.mean(ang(prd, tru))), "label_r_rmse_deg": math.sqrt(np.mean(ang(lab, tru) ** 2)),
            "label_pred_t_rms": math.sqrt(np.mean(np.sum((lab[:, :3] - prd[:, :3]) ** 2, 1)))}


def test_streamed_sums_equal_the_definition():
    rng = np.random.default_rng(0)
    tru = _steps(40, 1)
    seqs = np.repeat([0, 3], 20)
    scale = np.where(seqs == 0, 0.01, 0.03)[:, None]          # each sequence its own SSM-VO scale
    prd = tru * np.hstack([scale.repeat(3, 1), np.ones((40, 3))]) + 0.002 * rng.standard_normal((40, 6))
    lab = tru * np.hstack([scale.repeat(3, 1), np.ones((40, 3))]) + 0.0005 * rng.standard_normal((40, 6))
    d = LabelDiagnostics({})
    for chunk in np.array_split(np.arange(40), 7):             # streamed in uneven steps
        d.add("labelled", seqs[chunk], lab[chunk], prd[chunk], tru[chunk])
    got = d.summary()["labelled"]
    want = _direct(seqs, lab, prd, tru)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-9), k
    assert got["pairs"] == 40 and set(got["sequences"]) == {"00", "03"}
    assert got["sequences"]["03"]["scale"] == pytest.approx(1 / 0.03, rel=0.05)
    assert got["label_to_pred_t"] < 0.5 and got["label_to_pred_t"] == pytest.approx(
        got["label_t_rmse_m"] / got["pred_t_rmse_m"])
    assert got["label_t_rel"] == pytest.approx(got["label_t_rmse_m"] / got["gt_step_rms_m"])
    assert d.summary()["valid"] == {"pairs": 0}


def test_exact_labels_have_zero_error_and_metric_labels_show_their_scale():
    tru = _steps(30, 2)
    prd = tru.copy()
    prd[:, :3] *= 0.02
    prd[:, :3] += 0.001 * np.random.default_rng(3).standard_normal((30, 3))
    exact = tru.copy()
    exact[:, :3] *= 0.02                                       # right shape, in the prediction's scale
    d = LabelDiagnostics({})
    d.add("labelled", np.zeros(30, int), exact, prd, tru)
    s = d.summary()["labelled"]
    assert s["label_r_rmse_deg"] == pytest.approx(0.0, abs=1e-6) and s["pred_r_rmse_deg"] == pytest.approx(0.0,
                                                                                                         abs=1e-6)
    assert s["label_t_rmse_own_scale_m"] < 1e-6           # the streamed sums resolve ~sqrt(eps) x step
    assert s["label_t_rmse_m"] < 0.1 * s["pred_t_rmse_m"]
    # metric labels (the "w/o PPnet" row's scale): their own-scale error is 0, in the prediction's scale huge
    d = LabelDiagnostics({})
    d.add("labelled", np.zeros(30, int), tru, prd, tru)
    s = d.summary()["labelled"]
    assert s["label_t_rmse_own_scale_m"] < 1e-6           # the streamed sums resolve ~sqrt(eps) x step
    assert s["label_to_pred_t"] > 10


def test_rotation_errors_and_true_steps():
    a = np.zeros((2, 6))
    b = np.zeros((2, 6))
    b[0, 4] = math.radians(3.0)
    b[1, 3:] = [math.radians(1.0), 0.0, 0.0]
    np.testing.assert_allclose(rotation_errors_deg(a, b), [3.0, 1.0], rtol=1e-9)
    rel = _steps(5, 4)
    G = geo.relative_to_absolute(geo.vec_to_se3(rel))          # 6 poses, motion k -> k+1 = rel[k]
    np.testing.assert_allclose(ground_truth_steps(G, [1, 5]), rel[[0, 4]], atol=1e-12)
    with pytest.raises(ValueError, match="targets"):
        ground_truth_steps(G, [0])


def test_observe_gates_subsets_skips_missing_ground_truth_and_resumes():
    rel = _steps(30, 5)
    G = geo.relative_to_absolute(geo.vec_to_se3(rel))          # 31 poses
    d = LabelDiagnostics({0: G})
    tgt = np.array([21, 22, 23, 24])
    true = rel[tgt - 1]
    pred = true.copy()
    pred[:, 3:] += 0.01                                        # rotations off, translations (scale 1) exact
    d.observe([0, 0, 0, 7], tgt, true, pred, valid=[True, True, False, True], gate=[True, False, True, True])
    s = d.summary()
    assert s["labelled"]["pairs"] == 1 and s["valid"]["pairs"] == 2      # gate needs valid; seq 7 has no gt
    assert s["pairs_without_ground_truth"] == 1
    assert s["labelled"]["label_t_rmse_m"] < 1e-7 and s["labelled"]["label_r_mean_deg"] < 1e-6
    assert s["labelled"]["pred_r_mean_deg"] > 0.5 and s["labelled"]["sequences"]["00"]["scale"] == pytest.approx(1.0)
    other = LabelDiagnostics({0: G})
    other.load_state_dict(d.state_dict())
    assert other.summary() == s
    assert len(DIAG_FIELDS) == len(next(iter(d.sums["valid"].values())))
    assert diagnostics_from_sums({}) == {"pairs": 0}


def test_fine_tune_records_the_diagnostics(tmp_kitti):
    """Through the real loss hook and step callback of a real MonoDepth2 fine-tune step: the labels (here the
    constant-velocity hint on true motions) and the predictions are compared with the ground truth."""
    import torch

    from motionhint.finetune.files import ground_truth_poses
    from motionhint.finetune.mlra import MLRA
    from motionhint.finetune.objective import MotionHint
    from motionhint.finetune.options import AblationConfig
    from motionhint.finetune.pose_manager import PoseManager
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system

    torch.set_num_threads(1)
    H = W = 64
    root = tmp_kitti({"00": 30}, size=(H, W))
    gt = ground_truth_poses(root, ["00", "11"], required=False)
    assert set(gt) == {0}
    true_rel = geo.se3_to_vec(geo.absolute_to_relative(gt[0]))
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, true_rel)
    row = AblationConfig(system="monodepth2", ppnet="unpaired", label_source="constant_velocity")
    mh = MotionHint(row, pm, MLRA(samples=1000), gt_poses=gt)
    ds = TripletDataset(root, ["00"], H, W, augment=False)
    items = [ds[f - 1] for f in (22, 25)]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "images_aug", "K", "K_inv")}
    batch.update(sequence=torch.zeros(2, dtype=torch.long), frame=torch.tensor([22, 25]),
                 flip=torch.tensor([False, True]))
    torch.manual_seed(0)
    out = build_system("monodepth2", SystemConfig(height=H, width=W))(batch)
    mh.loss_hook(batch, out, 0)
    mh.step_callback(batch, out, 0)
    s = mh.summary()["label_diagnostics"]
    assert s["labelled"]["pairs"] == 4 and s["valid"]["pairs"] == 4
    # the direct computation of the same four pairs, in the unflipped frame
    tgt = np.array([22, 25, 23, 26])
    pred = np.concatenate([out.rel_prev.detach().numpy(), out.rel_next.detach().numpy()]).astype(np.float64)
    pred[[1, 3]] *= np.array([-1.0, 1, 1, 1, -1, -1])
    want = _direct(np.zeros(4, int), true_rel[tgt - 2], pred, true_rel[tgt - 1])
    for k in ("pred_t_rmse_m", "label_t_rmse_m", "pred_r_mean_deg", "label_r_rmse_deg"):
        assert s["labelled"][k] == pytest.approx(want[k], rel=1e-4), k
