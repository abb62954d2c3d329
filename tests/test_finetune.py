"""MotionHint phase 3: Pose Manager, pseudo labels, motion loss, MLRA, and a real tiny fine-tune."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from motionhint import geometry as geo
from motionhint.config import from_dict, load_params
from motionhint.errors import ParamsError
from motionhint.finetune.mlra import MLRA, equalise_weights, lambda_update
from motionhint.finetune.objective import MotionHint
from motionhint.finetune.options import AblationConfig, FinetuneConfig
from motionhint.finetune.pose_manager import PoseManager
from motionhint.finetune.pseudo_labels import (
    centred_last_pose, combine_sources, confidence_from_uncertainty, ground_truth_labels, gt_target_in_centre,
    label_gate, pair_errors,
)
from motionhint.finetune.vectors import MIRROR, mirror

ROOT = Path(__file__).resolve().parents[1]


def random_motions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = np.zeros((n, 6))
    v[:, 2] = 1.0 + 0.1 * rng.standard_normal(n)
    v[:, :2] = 0.05 * rng.standard_normal((n, 2))
    v[:, 3:] = 0.02 * rng.standard_normal((n, 3))
    return v


# --------------------------------------------------------------------------------------------------------------
# Pose Manager
# --------------------------------------------------------------------------------------------------------------

def test_update_lower_loss_wins():
    pm = PoseManager({(0, 2): 10})
    a = np.full((1, 6), 1.0)
    b = np.full((1, 6), 2.0)
    c = np.full((1, 6), 3.0)
    # sample at frame 4 writes entries 4 (prev) and 5 (next)
    assert pm.update([0], [4], a, b, [0.5]) == 2
    np.testing.assert_array_equal(pm.motions(0)[4], 1.0)
    np.testing.assert_array_equal(pm.motions(0)[5], 2.0)
    # a worse sample changes nothing
    assert pm.update([0], [4], c, c, [0.6]) == 0
    np.testing.assert_array_equal(pm.motions(0)[4], 1.0)
    # an exact tie keeps the stored value
    assert pm.update([0], [4], c, c, [0.5]) == 0
    # the sample at frame 5 with a lower loss wins entry 5 (its prev) and writes entry 6
    assert pm.update([0], [5], c, c, [0.4]) == 2
    np.testing.assert_array_equal(pm.motions(0)[5], 3.0)
    np.testing.assert_array_equal(pm.losses(0)[[4, 5, 6]], np.float32([0.5, 0.4, 0.4]))
    # untouched entries stay +inf and unfilled
    assert np.isinf(pm.losses(0)[7]) and not pm.filled(0)[7]
    # non-finite losses or predictions are never stored
    assert pm.update([0], [7], np.full((1, 6), np.nan), a, [0.1]) == 1
    assert not pm.filled(0)[7] and pm.filled(0)[8]
    assert pm.update([0], [2], a, a, [np.inf]) == 0


def test_update_within_one_batch_is_sequential():
    pm = PoseManager({(3, 2): 8})
    prev = np.array([[1.0] * 6, [2.0] * 6, [3.0] * 6])
    nxt = prev + 10
    # samples 0 and 2 both write entries 2 and 3; sample 1 at frame 2 writes entries 2, 3 with a lower loss
    pm.update([3, 3, 3], [2, 2, 2], prev, nxt, [0.3, 0.1, 0.1])
    np.testing.assert_array_equal(pm.motions(3)[2], 2.0)     # the lowest loss, the first of the tie
    np.testing.assert_array_equal(pm.motions(3)[3], 12.0)


def test_update_mirrors_flipped_samples_back():
    pm = PoseManager({(0, 2): 6})
    v = random_motions(2, seed=1).astype(np.float32)
    pm.update([0, 0], [1, 3], v, v, [0.1, 0.1], flips=[True, False])
    np.testing.assert_allclose(pm.motions(0)[1], v[0] * MIRROR)
    np.testing.assert_allclose(pm.motions(0)[3], v[1])


def test_mirror_is_the_reflected_motion():
    S = np.diag([-1.0, 1.0, 1.0, 1.0])
    v = random_motions(5, seed=2)
    expected = geo.se3_to_vec(S @ geo.vec_to_se3(v) @ S)
    np.testing.assert_allclose(mirror(v), expected, atol=1e-12)
    np.testing.assert_allclose(mirror(torch.from_numpy(v)).numpy(), expected, atol=1e-12)


def test_update_ignores_entries_outside_the_sequence():
    pm = PoseManager({(0, 2): 5})
    one = np.ones((2, 6))
    pm.update([0, 0], [0, 4], one, one, [0.1, 0.1])          # entry 0 and entry 5 do not exist
    assert pm.filled(0).tolist() == [False, True, False, False, True]


def test_unknown_store_is_an_error():
    pm = PoseManager({(0, 2): 5})
    with pytest.raises(KeyError, match="no store for sequence 01"):
        pm.update([1], [2], np.ones((1, 6)), np.ones((1, 6)), [0.1])


def test_windows_need_index_20_and_all_entries():
    n = 40
    pm = PoseManager({(5, 2): n})
    rel = random_motions(n - 1, seed=3)
    pm.set_motions(5, rel)
    w, valid = pm.windows([5, 5, 5, 5, 5], [19, 20, 21, 39, 40])
    assert valid.tolist() == [False, True, True, True, False]
    # target 20 uses entries 1..19 (motions of frames 0..19)
    np.testing.assert_allclose(w[1], rel[0:19].astype(np.float32))
    np.testing.assert_allclose(w[3], rel[19:38].astype(np.float32))
    assert np.all(w[0] == 0) and np.all(w[4] == 0)
    # one missing entry invalidates every window that contains it
    pm2 = PoseManager({(5, 2): n})
    pm2.update([5] * 37, np.arange(1, 38), rel[:37], rel[1:38], np.ones(37))   # fills entries 1..38
    assert pm2.filled(5)[1:39].all() and not pm2.filled(5)[39]
    pm3 = PoseManager({(5, 2): n})
    frames = [f for f in range(1, 38) if f not in (24, 25)]   # entry 25 is written by frames 24 and 25 only
    pm3.update([5] * len(frames), frames, rel[np.array(frames) - 1], rel[frames], np.ones(len(frames)))
    assert not pm3.filled(5)[25] and pm3.filled(5)[24] and pm3.filled(5)[26]
    _, v_all = pm3.windows([5] * 20, np.arange(20, 40))
    # target t reads entries t-19 .. t-1: valid up to t = 25, then entry 25 is inside the window
    assert v_all.tolist() == [t <= 25 for t in range(20, 40)]


def test_memory_is_proportional_to_frames():
    small = PoseManager({(0, 2): 100})
    big = PoseManager({(0, 2): 1000, (1, 2): 1000})
    per_frame = 6 * 4 + 4 + 1
    assert small.nbytes == 100 * per_frame
    assert big.nbytes == 2000 * per_frame


def test_state_round_trip():
    pm = PoseManager({(0, 2): 30, (4, 2): 25})
    pm.set_motions(0, random_motions(29), np.linspace(1, 2, 29))
    pm.update([4], [3], np.ones((1, 6)), 2 * np.ones((1, 6)), [0.2])
    other = PoseManager({(0, 2): 30, (4, 2): 25})
    other.load_state_dict(pm.state_dict())
    for seq in (0, 4):
        np.testing.assert_array_equal(other.motions(seq), pm.motions(seq))
        np.testing.assert_array_equal(other.losses(seq), pm.losses(seq))
        np.testing.assert_array_equal(other.filled(seq), pm.filled(seq))
    wrong = PoseManager({(0, 2): 31, (4, 2): 25})
    with pytest.raises(Exception, match="wrong size"):
        wrong.load_state_dict(pm.state_dict())


# --------------------------------------------------------------------------------------------------------------
# labels and the motion loss
# --------------------------------------------------------------------------------------------------------------

def test_centred_last_pose_matches_ppnet_centralization():
    from motionhint.ppnet.labels import centralize_relative

    rel = random_motions(19 * 3, seed=4).reshape(3, 19, 6)
    centred = centralize_relative(rel)                       # [3, 20, 6]
    np.testing.assert_allclose(geo.se3_to_vec(centred_last_pose(rel)), centred[:, -1], atol=1e-10)


def test_ground_truth_label_is_the_true_motion_when_predictions_are_true():
    G = geo.relative_to_absolute(geo.vec_to_se3(random_motions(40, seed=5)))      # 41 frames
    rel = geo.se3_to_vec(geo.absolute_to_relative(G))                            # rel[k-1] = motion k-1 -> k
    targets = np.array([20, 27, 40])
    windows = np.stack([rel[t - 20:t - 1] for t in targets])                     # entries t-19 .. t-1
    label = ground_truth_labels(windows, gt_target_in_centre(G, targets))
    np.testing.assert_allclose(label, rel[targets - 1], atol=1e-10)
    # predictions at half the metric scale: the label no longer is the metric motion (scale inconsistency)
    half = windows.copy()
    half[..., :3] *= 0.5
    label_half = ground_truth_labels(half, gt_target_in_centre(G, targets))
    assert np.all(np.linalg.norm(label_half[:, :3] - rel[targets - 1, :3], axis=1) > 1.0)
    np.testing.assert_allclose(label_half[:, 3:], rel[targets - 1, 3:], atol=1e-10)   # rotations unaffected


def test_ground_truth_label_on_real_kitti(shared_data):
    from motionhint.trajectory import read_trajectory

    G = read_trajectory(shared_data / "kitti_odometry" / "poses" / "07.txt", "kitti").poses
    rel = geo.se3_to_vec(geo.absolute_to_relative(G))
    targets = np.arange(20, len(G), 97)
    windows = np.stack([rel[t - 20:t - 1] for t in targets])
    label = ground_truth_labels(windows, gt_target_in_centre(G, targets))
    np.testing.assert_allclose(label, rel[targets - 1], atol=1e-6)
    # the centred-frame geometry: T_{c<-t} = T_{c<-t-1} @ rel_t
    T = gt_target_in_centre(G, targets)
    np.testing.assert_allclose(T, centred_last_pose(windows) @ geo.vec_to_se3(rel[targets - 1]), atol=1e-6)


def test_pair_error_zero_at_label_and_scaled_by_confidence():
    label = torch.tensor(random_motions(4, seed=6), dtype=torch.float32)
    pred = label.clone().requires_grad_(True)
    gate = torch.tensor([True, True, True, True])
    err = pair_errors(label, pred, torch.tensor([1.0, 0.9, 0.5, 0.1]), gate)
    assert torch.all(err == 0)
    err.sum().backward()
    assert torch.all(torch.isfinite(pred.grad)) and torch.all(pred.grad == 0)

    offset = torch.zeros(4, 6)
    offset[:, 2] = 0.3
    offset[:, 4] = 0.4                                         # || offset || = 0.5
    c = torch.tensor([1.0, 0.9, 0.5, 0.1])
    err = pair_errors(label, label + offset, c, gate)
    torch.testing.assert_close(err, 0.5 * c)


def test_threshold_gating():
    u = torch.tensor([0.0, 1e-5, 2.5e-5, 1e-3])
    c = confidence_from_uncertainty(u)
    torch.testing.assert_close(c, torch.tensor([1.0, 1000 ** (-0.01), 1000 ** (-0.025), 1000 ** (-1.0)]))
    valid = torch.tensor([True, True, True, False])
    assert label_gate(c, valid, 0.85).tolist() == [True, True, False, False]       # c = 0.933, 0.841
    assert label_gate(c, valid, 0.825).tolist() == [True, True, True, False]      # c = 0.841 > 0.825
    assert label_gate(c, valid, 0.80, use_threshold=False).tolist() == [True, True, True, False]
    assert torch.all(confidence_from_uncertainty(u, use_uncertainty=False) == 1)
    # gated pairs contribute neither loss nor gradient
    label = torch.zeros(4, 6)
    pred = torch.ones(4, 6, requires_grad=True)
    err = pair_errors(label, pred, c, label_gate(c, valid, 0.85))
    assert err[2] == 0 and err[3] == 0 and err[0] > 0
    err.sum().backward()
    assert torch.all(pred.grad[2:] == 0) and torch.any(pred.grad[0] != 0)


def test_combine_sources_weights_pairs_by_shares():
    ep = torch.tensor([1.0, 2.0, 0.0])
    en = torch.tensor([3.0, 0.0, 5.0])
    sw = torch.tensor([[0.25, 0.75], [1.0, 0.0], [0.5, 0.5]])
    torch.testing.assert_close(combine_sources(ep, en, sw), torch.tensor([2.5, 2.0, 2.5]))
    with pytest.raises(ValueError):
        combine_sources(ep, en, sw[:, :1])


# --------------------------------------------------------------------------------------------------------------
# MLRA
# --------------------------------------------------------------------------------------------------------------

def test_equalisation_balances_weighted_losses():
    w = equalise_weights([0.5, 0.5], [0.12, 0.003])
    assert math.isclose(w[0] * 0.12, w[1] * 0.003, rel_tol=1e-12)
    assert math.isclose(w.sum(), 1.0, rel_tol=1e-12)


def test_mlra_once_updates_after_the_samples():
    m = MLRA(samples=10, mode="once")
    assert m.weights.tolist() == [0.5, 0.5]
    for _ in range(2):
        assert not m.observe([0.2, 0.01], 4)                  # 8 samples: not yet
    assert m.observe([0.1, 0.03], 4)                          # 12 samples: update
    means = np.array([(0.2 * 8 + 0.1 * 4) / 12, (0.01 * 8 + 0.03 * 4) / 12])
    assert math.isclose(m.weights[0] * means[0], m.weights[1] * means[1], rel_tol=1e-12)
    frozen = m.weights.copy()
    for _ in range(10):
        m.observe([0.5, 0.5], 4)
    assert np.array_equal(m.weights, frozen) and m.updates == 1


def test_mlra_periodic_lambda_rule():
    m = MLRA(samples=4, mode="periodic", lam=1.0)
    m.observe([0.2, 0.02], 4)                                  # equalise
    w1 = m.weights.copy()
    prev_means = np.array([0.2, 0.02])
    prev_total = float(np.sum(w1 * prev_means))
    m.observe([0.1, 0.015], 4)                                 # loss 1 halves, loss 2 drops by a quarter
    T = float(np.sum(w1 * [0.1, 0.015]))
    factor = np.clip(1 + 1.0 * ((T / prev_total) * (prev_means / np.array([0.1, 0.015])) - 1), 0.5, 2)
    expected = w1 * factor / np.sum(w1 * factor)
    np.testing.assert_allclose(m.weights, expected, rtol=1e-12)
    np.testing.assert_allclose(lambda_update(w1, [0.1, 0.015], prev_means, prev_total, 1.0), expected)
    # lambda > 0 moves weight towards the loss that descends faster (loss 1 here)
    assert m.weights[0] / m.weights[1] > w1[0] / w1[1]
    # the clip: an extreme ratio changes a weight by at most a factor of 2 before normalisation
    w = lambda_update([0.5, 0.5], [1e-6, 1.0], [1.0, 0.1], 1.0, 1.0)       # raw factors 5e5 and 0.05
    assert math.isclose(w[0] / w[1], 2.0 / 0.5, rel_tol=1e-12) and math.isclose(w.sum(), 1.0)


def test_mlra_skips_a_loss_that_never_occurred_and_disabled_is_fixed():
    m = MLRA(samples=4)
    assert not m.observe([0.2, 0.0], 4)
    assert m.weights.tolist() == [0.5, 0.5] and m.history[-1]["skipped"]
    assert m.observe([0.2, 0.01], 4)
    off = MLRA(samples=1, enabled=False)
    off.observe([0.2, 0.01], 8)
    assert off.weights.tolist() == [1.0, 1.0]
    restored = MLRA(samples=4)
    restored.load_state_dict(m.state_dict())
    assert np.array_equal(restored.weights, m.weights) and restored.updates == 1


def test_mlra_averages_each_loss_over_its_own_samples():
    # the motion loss exists for 1 of 4 samples in the first batch and none in the second: its mean is that
    # sample's loss, not diluted by the unlabelled ones (which would inflate its weight 8x here)
    m = MLRA(samples=8)
    assert not m.observe([0.2, 0.04], [4, 1])
    assert m.observe([0.2, 0.0], [4, 0])
    assert m.history[-1]["means"] == [0.2, 0.04]
    assert math.isclose(m.weights[0] * 0.2, m.weights[1] * 0.04, rel_tol=1e-12)
    # a period in which the motion loss never occurred is skipped, and the next one tried
    p = MLRA(samples=4)
    assert not p.observe([0.2, 0.5], [4, 0]) and p.history[-1]["skipped"] and p.updates == 0
    assert p.history[-1]["means"] == [0.2, None]
    json.dumps(p.history, allow_nan=False)                  # written to history.json as it is
    restored = MLRA(samples=4)
    restored.load_state_dict(p.state_dict())
    assert restored.observe([0.2, 0.05], [4, 2]) and restored.updates == 1


# --------------------------------------------------------------------------------------------------------------
# params
# --------------------------------------------------------------------------------------------------------------

def test_params_ablations_and_finetune_section_parse():
    params = load_params(ROOT / "params.yaml")
    names = list(params["ablations"])
    assert len(names) == 16
    rows = {n: from_dict(AblationConfig, params["ablations"][n], f"ablations.{n}") for n in names}
    assert not rows["monodepth2-baseline"].motion_loss and not rows["scdepth-baseline"].motion_loss
    assert rows["monodepth2-paired"].threshold == 0.85 and rows["monodepth2-unpaired"].threshold == 0.825
    assert rows["monodepth2-no_ppnet"].label_source == "ground_truth"
    assert rows["monodepth2-cv_hint"].label_source == rows["scdepth-cv_hint"].label_source == "constant_velocity"
    assert not rows["monodepth2-no_mlra"].mlra
    assert not rows["monodepth2-no_uncertainty"].use_uncertainty
    assert not rows["monodepth2-no_threshold"].use_threshold
    cfg = from_dict(FinetuneConfig, params.get("finetune"), "finetune")
    tc = cfg.train_config(params["seed"])
    assert tc.lr == params["finetune"]["train"]["lr"] and tc.seed == params["seed"]
    assert cfg.resolved(params["seed"])["train"]["max_steps_per_epoch"] == tc.max_steps_per_epoch
    # the fine-tuning defaults under a partial train block; the trainer's keys are checked strictly
    partial = from_dict(FinetuneConfig, {"train": {"lr": 3e-6}}, "finetune").train_config(1)
    assert (partial.lr, partial.epochs, partial.batch_size, partial.lr_milestones) == (3e-6, 1, 4, [])
    with pytest.raises(ParamsError, match=r"finetune\.train: unknown key 'learning_rate'"):
        from_dict(FinetuneConfig, {"train": {"learning_rate": 1e-5}}, "finetune")
    with pytest.raises(ParamsError, match=r"finetune\.train\.lr: must be > 0"):
        from_dict(FinetuneConfig, {"train": {"lr": -1.0}}, "finetune")
    with pytest.raises(ParamsError, match=r"finetune\.train\.seed: .*top-level seed"):
        from_dict(FinetuneConfig, {"train": {"seed": 4}}, "finetune")
    with pytest.raises(ParamsError, match=r"finetune\.train\.epochs: must be >= 1"):
        from_dict(FinetuneConfig, {"train": {"epochs": 0}}, "finetune")
    with pytest.raises(ParamsError, match="unknown key 'treshold'"):
        from_dict(AblationConfig, {"system": "monodepth2", "ppnet": "unpaired", "treshold": 0.8}, "ablations.x")
    with pytest.raises(ParamsError, match="threshold"):
        from_dict(AblationConfig, {"system": "monodepth2", "ppnet": "unpaired", "threshold": 1.5}, "ablations.x")


# --------------------------------------------------------------------------------------------------------------
# the objective on real system outputs, and a real tiny fine-tune end to end
# --------------------------------------------------------------------------------------------------------------

H, W = 64, 64


@pytest.fixture
def one_thread():
    """Tiny networks gain nothing from a second intra-op thread, and on a shared 2-core machine an OpenMP
    team waiting for a descheduled thread can make a step 20x slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def confident_ppnet(seed: int = 0):
    """A real PPNet whose variance head predicts log-variances of -20 (u ~ 1e-8, c ~ 1)."""
    from motionhint.ppnet.model import PPNet

    torch.manual_seed(seed)
    net = PPNet()
    with torch.no_grad():
        net.fn_variance.weight.zero_()
        net.fn_variance.bias.fill_(-20.0)
    return net


def tiny_batch(root: Path, frames: list[int], flips: list[bool] | None = None) -> dict:
    from motionhint.ssmvo.data import TripletDataset

    ds = TripletDataset(root, ["00"], H, W, augment=False)
    items = [ds[f - 1] for f in frames]                   # sample index i is target frame i + 1
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "images_aug", "K", "K_inv")}
    batch["sequence"] = torch.tensor([it["sequence"] for it in items])
    batch["frame"] = torch.tensor([it["frame"] for it in items])
    batch["flip"] = torch.tensor(flips or [False] * len(items))
    return batch


def test_loss_hook_on_a_real_system(tmp_kitti, one_thread):
    from motionhint.ssmvo.systems import SystemConfig, build_system

    root = tmp_kitti({"00": 30}, size=(H, W))
    torch.manual_seed(0)
    system = build_system("monodepth2", SystemConfig(height=H, width=W))
    batch = tiny_batch(root, [5, 21, 22, 28])
    out = system(batch)
    pm = PoseManager({(0, 2): 30})
    # every motion known: the label windows of targets 21, 22, 23, 28, 29 are valid, those of 5, 6 are not
    pm.set_motions(0, random_motions(29, seed=7), np.full(29, 1.0))
    row = AblationConfig(system="monodepth2", ppnet="unpaired")
    mh = MotionHint(row, pm, MLRA(samples=1000), ppnet=confident_ppnet())
    total, logs = mh.loss_hook(batch, out, 0)
    assert logs["valid_pairs"] == 6 and logs["labelled_pairs"] == 6
    assert logs["labelled_share"] == 0.75 and logs["labelled_pair_share"] == 0.75
    assert logs["mean_confidence"] > 0.999 and logs["loss_motion"] > 0
    torch.testing.assert_close(total, 0.5 * out.loss + 0.5 * torch.tensor(logs["loss_motion"]))
    total.backward()
    assert any(p.grad is not None and torch.any(p.grad != 0) for p in system.pose.parameters())
    # the Pose Manager takes the batch's predictions where their loss (< 1.0 stored) is lower
    mh.step_callback(batch, out, 0)
    np.testing.assert_allclose(pm.motions(0)[21], out.rel_prev[1].detach().numpy(), rtol=1e-6)
    assert np.all(pm.losses(0)[[5, 6, 21, 22, 23, 28, 29]] < 1.0)
    # an unconfident PPnet (c ~ 0) gives no motion loss with the threshold, a tiny weighted one without
    unsure = confident_ppnet()
    with torch.no_grad():
        unsure.fn_variance.bias.fill_(-3.0)                  # u = 6 e^-3 ~ 0.3, c = 1000^-300
    out = system(batch)
    _, logs = MotionHint(row, pm, MLRA(samples=1000), ppnet=unsure).loss_hook(batch, out, 0)
    assert logs["labelled_pairs"] == 0 and logs["loss_motion"] == 0
    # skip: only labelled samples enter both terms
    skip = MotionHint(row, pm, MLRA(samples=1000), ppnet=confident_ppnet(), unlabelled="skip")
    total, logs = skip.loss_hook(batch, out, 0)
    torch.testing.assert_close(torch.tensor(logs["loss_origin"]), out.sample_losses[1:].mean().detach())


def test_flipped_sample_gets_the_mirrored_label(tmp_kitti, one_thread):
    from motionhint.ssmvo.systems import SystemConfig, build_system

    root = tmp_kitti({"00": 30}, size=(H, W))
    torch.manual_seed(0)
    system = build_system("monodepth2", SystemConfig(height=H, width=W))
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, random_motions(29, seed=8))
    row = AblationConfig(system="monodepth2", ppnet="unpaired")
    mh = MotionHint(row, pm, MLRA(samples=1000), ppnet=confident_ppnet())
    label, conf, valid = mh.labels(np.array([0]), np.array([24]))
    batch = tiny_batch(root, [24, 24], flips=[False, True])
    out = system(batch)
    # make the predictions equal to the label (unflipped sample) and to the mirrored label (flipped sample)
    out.rel_prev = torch.from_numpy(np.stack([label[0], label[0] * MIRROR])).requires_grad_(True)
    out.rel_next = out.rel_next.detach()
    out.source_weights = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    _, logs = mh.loss_hook(batch, out, 0)
    assert logs["labelled_pairs"] == 4 and logs["loss_motion"] < 1e-6


def _write_pretrained_and_ppnet(tmp_path: Path, system_name: str) -> tuple[Path, Path]:
    from motionhint.ppnet.checkpoints import save_ppnet
    from motionhint.ssmvo.systems import SystemConfig, build_system

    torch.manual_seed(1)
    pre = tmp_path / "models" / "pretrain"
    build_system(system_name, SystemConfig(height=H, width=W)).save(pre / system_name)
    ppn = tmp_path / "models" / "ppnet"
    save_ppnet(ppn / "unpaired", confident_ppnet(), {"centralize": True, "scale_range_used": [0.5, 2.0]})
    return pre, ppn


@pytest.mark.slow
def test_stage_fine_tunes_end_to_end(tmp_kitti, tmp_path, monkeypatch, capsys, one_thread):
    import yaml

    from motionhint.trajectory import read_trajectory

    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    import stages.fill as fill_stage
    import stages.finetune as stage

    root = tmp_kitti({"00": 30, "09": 6}, size=(H, W))
    pre, ppn = _write_pretrained_and_ppnet(tmp_path, "monodepth2")
    params = {
        "seed": 3, "device": "cpu", "num_threads": 0,
        "dataset": {"root": str(root), "train_sequences": ["00"], "test_sequences": ["09"]},
        "finetune": {"train": {"epochs": 1, "max_steps_per_epoch": 3, "batch_size": 4, "lr": 1e-4},
                     "mlra_samples": 8, "predict_batch": 4, "depth_stride": 2},
        "ablations": {"md-unpaired": {"system": "monodepth2", "ppnet": "unpaired", "threshold": 0.825},
                      "md-baseline": {"system": "monodepth2", "ppnet": "none", "motion_loss": False}},
    }
    pfile = tmp_path / "params.yaml"
    pfile.write_text(yaml.safe_dump(params))
    out = tmp_path / "models" / "finetune"
    resume = tmp_path / "models" / ".resume"
    fills = tmp_path / "models" / "fill"
    args = ["--params", str(pfile), "--pretrain", str(pre), "--ppnet", str(ppn), "--out", str(out),
            "--resume-root", str(resume), "--fill", str(fills), "--metrics", str(tmp_path / "metrics"),
            "--no-progress"]
    # without the fill stage's output a motion row stops with an error naming the stage, and writes nothing
    assert stage.main(["--ablation", "md-unpaired", *args]) == 2
    assert "fill@monodepth2" in capsys.readouterr().err and not (out / "md-unpaired").exists()
    assert stage.main(["--ablation", "md-baseline", *args]) == 0          # a baseline does not read the fill
    assert json.loads((out / "md-baseline" / "summary.json").read_text())["fill"] is None
    assert fill_stage.main(["--system", "monodepth2", "--params", str(pfile), "--pretrain", str(pre),
                            "--out", str(fills)]) == 0
    info = json.loads((fills / "monodepth2" / "fill.json").read_text())
    assert info["identity"]["fill"] == "forward" and info["identity"]["sequences"] == ["00"]
    assert info["identity"]["height"] == H and info["stats"]["filled_fraction"] == 1.0
    assert sorted(p.name for p in (fills / "monodepth2").iterdir()) == ["fill.json", "pose_manager.npz"]
    rc = stage.main(["--ablation", "md-unpaired", *args])
    assert rc == 0
    d = out / "md-unpaired"
    for f in ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth", "system.json", "history.json",
              "summary.json", "train_history.json"):
        assert (d / f).is_file(), f
    traj = read_trajectory(d / "trajectories" / "09.txt", "kitti")
    assert len(traj) == 6
    depth = np.load(d / "depth" / "09.npz")
    assert depth["depth"].dtype == np.float16 and depth["depth"].shape == (3, H, W)
    assert depth["frames"].tolist() == [0, 2, 4]
    hist = json.loads((d / "history.json").read_text())
    summary = json.loads((d / "summary.json").read_text())
    metrics = json.loads((tmp_path / "metrics" / "md-unpaired.json").read_text())
    assert metrics["labelled_share"] > 0 and metrics["label_diagnostics"]["labelled"]["pairs"] > 0
    assert metrics["label_diagnostics"]["labelled"]["label_t_rmse_m"] > 0
    assert len(hist["step"]) == 3 and summary["global_step"] == 3
    assert sum(hist["labelled_pairs"]) > 0 and summary["labelled_share"] > 0      # the motion loss was applied
    assert all(v > 0 for v, n in zip(hist["loss_motion"], hist["labelled_pairs"]) if n > 0)
    # MLRA equalised after 8 samples (step 2): from then on the weighted losses are balanced on average
    assert hist["w_origin"][:2] == [0.5, 0.5] and hist["w_origin"][2] != 0.5
    ev = hist["mlra_events"][0]
    np.testing.assert_allclose(ev["after"][0] * ev["means"][0], ev["after"][1] * ev["means"][1], rtol=1e-9)
    assert summary["fill"]["filled_fraction"] == 1.0                 # read from the fill stage's output
    assert summary["fill"]["read_from"] == str(fills / "monodepth2" / "pose_manager.npz")
    assert not any(resume.iterdir())                                  # finished: no resume state left
    # the fine-tuned model differs from the pre-trained one
    a = torch.load(d / "pose.pth", weights_only=True)
    b = torch.load(pre / "monodepth2" / "pose.pth", weights_only=True)
    assert any(not torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_run_finetune_ground_truth_labels_scdepth_is_deterministic(tmp_kitti, tmp_path, one_thread):
    """The "w/o PPnet" row on SC-Depth with the pose-only fill: labels from the ground truth, and two runs
    with the same seed give the same numbers bit for bit."""
    from motionhint.finetune.files import ground_truth_poses
    from motionhint.finetune.run import run_finetune
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import load_system

    root = tmp_kitti({"00": 26}, size=(H, W))
    pre, _ = _write_pretrained_and_ppnet(tmp_path, "scdepth")
    row = AblationConfig(system="scdepth", ppnet="unpaired", label_source="ground_truth")
    cfg = FinetuneConfig(train={"epochs": 1, "max_steps_per_epoch": 2, "batch_size": 4, "lr": 1e-4}, fill="pose",
                         predict_batch=8, mlra_samples=4)
    from motionhint.finetune.fill import FillConfig, fill_identity, folder_digest, make_fill, write_fill
    from motionhint.finetune.pose_manager import PoseManager

    runs = []
    fill_dir = tmp_path / "fill"
    for k in range(2):                       # the second run reads the fill the first one wrote
        system = load_system(pre / "scdepth", "scdepth")
        ds = TripletDataset(root, ["00"], H, W, augment=True, seed=5)
        expect = fill_identity("scdepth", ds, FillConfig("pose", 8), "cpu", folder_digest(pre / "scdepth"))
        if k == 1:
            pm = PoseManager.for_dataset(ds)
            write_fill(fill_dir, pm, make_fill(pm, load_system(pre / "scdepth", "scdepth"), ds,
                                               FillConfig("pose", 8), "cpu"), expect)
        runs.append(run_finetune(system, ds, row, cfg, seed=5, gt_poses=ground_truth_poses(root, ["00"]),
                                 out_dir=None, resume_dir=None, device="cpu", progress=False,
                                 fill_dir=fill_dir if k == 1 else None, fill_expect=expect))
    a, b = runs
    assert a.summary["fill"]["mode"] == "pose" and a.summary["fill"]["filled_fraction"] == 1.0
    assert "read_from" not in a.summary["fill"] and b.summary["fill"]["read_from"].startswith(str(fill_dir))
    assert a.history == b.history
    assert a.history["mean_confidence"] == [1.0 if n else None for n in a.history["valid_pairs"]]
    assert sum(a.history["labelled_pairs"]) > 0
    assert a.summary["mlra_updates"] == 1


def test_loss_hook_ground_truth_labels_on_scdepth(tmp_kitti, one_thread):
    """With the true motions in the Pose Manager, the "w/o PPnet" label is the true motion, so the motion loss
    is the share-weighted distance of SC-Depth's predictions to the ground truth (c = 1)."""
    from motionhint.finetune.files import ground_truth_poses
    from motionhint.ssmvo.systems import SystemConfig, build_system

    root = tmp_kitti({"00": 30}, size=(H, W))
    gt = ground_truth_poses(root, ["00"])
    true_rel = geo.se3_to_vec(geo.absolute_to_relative(gt[0]))            # true_rel[k-1]: motion k-1 -> k
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, true_rel)
    torch.manual_seed(0)
    system = build_system("scdepth", SystemConfig(height=H, width=W))
    batch = tiny_batch(root, [22, 25])
    out = system(batch)
    row = AblationConfig(system="scdepth", ppnet="unpaired", label_source="ground_truth", mlra=False)
    mh = MotionHint(row, pm, MLRA(enabled=False), gt_poses=gt)
    total, logs = mh.loss_hook(batch, out, 0)
    f = np.array([22, 25])
    e_prev = np.linalg.norm(true_rel[f - 1] - out.rel_prev.detach().double().numpy(), axis=1)
    e_next = np.linalg.norm(true_rel[f] - out.rel_next.detach().double().numpy(), axis=1)
    sw = out.source_weights.double().numpy()
    expected = np.mean(sw[:, 0] * e_prev + sw[:, 1] * e_next)
    assert math.isclose(logs["loss_motion"], expected, rel_tol=1e-5)
    assert logs["mean_confidence"] == 1.0 and logs["w_origin"] == logs["w_motion"] == 1.0
    torch.testing.assert_close(total, out.loss + torch.tensor(logs["loss_motion"]))


def test_extra_state_survives_a_weights_only_checkpoint(tmp_path):
    """MotionHint is the trainer's extra_state: its state must load with torch.load(weights_only=True)."""
    pm = PoseManager({(0, 2): 30, (2, 2): 25})
    pm.set_motions(0, random_motions(29), np.linspace(0.1, 0.2, 29))
    mlra = MLRA(samples=4)
    mlra.observe([0.2, 0.0], 4)                                      # a skipped update (a string in history)
    mlra.observe([0.2, 0.01], 4)
    mh = MotionHint(AblationConfig(system="monodepth2", ppnet="unpaired"), pm, mlra, ppnet=confident_ppnet())
    mh._record(0, {k: (float("nan") if k == "mean_confidence" else 1.0) for k in mh.history if k != "step"})
    torch.save({"extra": mh.state_dict()}, tmp_path / "last.pt")
    state = torch.load(tmp_path / "last.pt", weights_only=True)["extra"]
    other = MotionHint(AblationConfig(system="monodepth2", ppnet="unpaired"), PoseManager({(0, 2): 30, (2, 2): 25}),
                       MLRA(samples=4), ppnet=confident_ppnet())
    other.load_state_dict(state)
    np.testing.assert_array_equal(other.pm.motions(0), pm.motions(0))
    np.testing.assert_array_equal(other.pm.filled(2), pm.filled(2))
    assert np.array_equal(other.mlra.weights, mlra.weights) and other.mlra.history == mlra.history
    assert other.history == mh.history and other.history["mean_confidence"] == [None]


def test_pose_manager_fill_file_round_trip(tmp_path):
    from motionhint.errors import FormatError
    from motionhint.finetune.fill import load_pose_manager, save_pose_manager

    pm = PoseManager({(0, 2): 30, (7, 2): 22})
    pm.set_motions(7, random_motions(21, seed=9), np.linspace(0.3, 0.4, 21))
    save_pose_manager(pm, tmp_path / "c" / "fill.npz", {"mode": "pose", "seconds": 1.5})
    other = PoseManager({(0, 2): 30, (7, 2): 22})
    stats = load_pose_manager(other, tmp_path / "c" / "fill.npz")
    assert stats["mode"] == "pose" and stats["read_from"].endswith("fill.npz")
    for seq in (0, 7):
        np.testing.assert_array_equal(other.motions(seq), pm.motions(seq))
        np.testing.assert_array_equal(other.losses(seq), pm.losses(seq))
        np.testing.assert_array_equal(other.filled(seq), pm.filled(seq))
    (tmp_path / "bad.npz").write_bytes(b"not an archive")
    with pytest.raises(FormatError, match="bad.npz"):
        load_pose_manager(other, tmp_path / "bad.npz")
    with pytest.raises(FormatError, match="wrong size"):
        load_pose_manager(PoseManager({(0, 2): 31, (7, 2): 22}), tmp_path / "c" / "fill.npz")


def test_fill_config_reads_only_its_keys_and_names_the_removed_cache():
    from motionhint.finetune.fill import FillConfig

    cfg = FillConfig.from_finetune({"fill": "pose", "predict_batch": 3, "lr": "not the fill's", "train": {}})
    assert (cfg.fill, cfg.predict_batch) == ("pose", 3)
    assert FillConfig.from_finetune(None) == FillConfig()
    defaults = FinetuneConfig()
    assert (FillConfig().fill, FillConfig().predict_batch) == (defaults.fill, defaults.predict_batch)
    with pytest.raises(ParamsError, match="fill_cache.*fill@<system>"):
        FillConfig.from_finetune({"fill": "pose", "fill_cache": True})
    with pytest.raises(ParamsError, match="finetune.fill"):
        FillConfig.from_finetune({"fill": "both"})
    with pytest.raises(ParamsError, match="unknown key 'fill_cache'"):
        from_dict(FinetuneConfig, {"fill_cache": True}, "finetune")


@pytest.mark.parametrize("kind", ["pose", "forward"])
def test_fill_is_seed_independent_and_round_trips(tmp_kitti, tmp_path, kind, one_thread):
    """The fill stage's library function: the same model and frames give the same Pose Manager whatever the
    seed (so the fill's identity leaves the seed out), and what write_fill wrote read_fill loads unchanged."""
    from motionhint.errors import FormatError
    from motionhint.finetune.fill import FillConfig, fill_identity, folder_digest, make_fill, read_fill, write_fill
    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import load_system

    # no PPnet window here, so short sequences do: 8 and 4 samples, i.e. two batches of 5 (the second partial)
    # and one partial batch; each fill predicts 16 frames instead of the 36 of 24 + 12
    root = tmp_kitti({"00": 10, "02": 6}, size=(H, W))
    pre, _ = _write_pretrained_and_ppnet(tmp_path, "monodepth2")
    cfg = FillConfig(kind, 5)
    ds = TripletDataset(root, ["00", "02"], H, W, augment=True, seed=1)
    pms = []
    for seed in (0, 7):
        seed_everything(seed)
        pm = PoseManager.for_dataset(ds)
        stats = make_fill(pm, load_system(pre / "monodepth2", "monodepth2"), ds, cfg, "cpu")
        pms.append(pm)
    a, b = pms
    assert stats["mode"] == kind and stats["filled_fraction"] == 1.0 and ds.augment   # the caller's set unchanged
    for seq in (0, 2):
        np.testing.assert_array_equal(a.motions(seq), b.motions(seq))
        np.testing.assert_array_equal(a.losses(seq), b.losses(seq))
    if kind == "forward":
        assert np.all(np.isfinite(a.losses(0)[1:]))          # entries carry their photometric loss
    else:
        assert np.all(np.isinf(a.losses(0)[1:]))
    ident = fill_identity("monodepth2", ds, cfg, "cpu", folder_digest(pre / "monodepth2"))
    write_fill(tmp_path / "fill", a, stats, ident)
    c = PoseManager.for_dataset(ds)
    assert read_fill(tmp_path / "fill", c, ident)["mode"] == kind
    np.testing.assert_array_equal(c.motions(2), a.motions(2))
    np.testing.assert_array_equal(c.filled(0), a.filled(0))
    # a fill made from other inputs, or none at all, is an error naming what differs and the stage to rerun
    other = fill_identity("monodepth2", ds, FillConfig("forward" if kind == "pose" else "pose", 5), "cpu",
                          ident["pretrain_digest"])
    with pytest.raises(FormatError, match=r"fill: fill '.*', now .*fill@monodepth2"):
        read_fill(tmp_path / "fill", c, other)
    with pytest.raises(FormatError, match="pretrain_digest"):
        read_fill(tmp_path / "fill", c, {**ident, "pretrain_digest": "0" * 12})
    with pytest.raises(FormatError, match="no Pose Manager fill here.*fill@monodepth2"):
        read_fill(tmp_path / "nofill", c, ident)
