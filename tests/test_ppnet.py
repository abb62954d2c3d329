"""PPnet: architecture, windows, centralization, pseudo labels, training, evaluation, checkpoints, the stage."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from motionhint import geometry as geo
from motionhint.errors import CheckpointError, DatasetError, FormatError, ParamsError
from motionhint.ppnet.checkpoints import load_ppnet, read_ppnet_info, save_ppnet
from motionhint.ppnet.data import load_segments
from motionhint.ppnet.evaluate import evaluate_windows
from motionhint.ppnet.labels import centralize_relative, confidence, pseudo_label, uncertainty, window_inputs
from motionhint.ppnet.model import PPNet, ppnet_loss, state_dict_shapes
from motionhint.ppnet.params import PPnetParams, SetupEntry, parse_ppnet_params
from motionhint.ppnet.scales import auto_scale_range, read_pretrain_metrics, resolve_scale_range, system_scales
from motionhint.ppnet.train import _batched_loss, train_ppnet
from motionhint.ppnet.variant import run_variant
from motionhint.ppnet.windows import Segment, WindowSet, make_windows, scale_windows, split_windows, to_tensor
from motionhint.trajectory import Trajectory, write_trajectory

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """PPnet's tensors are tiny: one intra-op thread is faster than several (and steadier on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------------------------------------------
# helpers: car-like trajectories written as real files
# --------------------------------------------------------------------------------------------------------------

def car_motions(n: int, seed: int, speed: float = 1.0) -> np.ndarray:
    """``n`` smooth car-like motions (6-vectors): speed and yaw rate vary slowly, little pitch and sway."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    rel = np.zeros((n, 6))
    rel[:, 2] = speed * (1.0 + 0.25 * np.sin(2 * np.pi * k / rng.uniform(60, 120) + rng.uniform(0, 2 * np.pi)))
    rel[:, 4] = 0.04 * np.sin(2 * np.pi * k / rng.uniform(40, 90) + rng.uniform(0, 2 * np.pi))
    rel[:, 3] = 0.002 * np.sin(2 * np.pi * k / 37.0)
    rel[:, 0] = 0.01 * rel[:, 4]
    return rel


def car_poses(n: int, seed: int, speed: float = 1.0) -> np.ndarray:
    return geo.relative_to_absolute(geo.vec_to_se3(car_motions(n - 1, seed, speed)))


def write_gt_root(root: Path, lengths: dict[str, int], speed: float = 1.0) -> Path:
    """A poses-only dataset root: ``poses/NN.txt`` in KITTI format."""
    for k, (seq, n) in enumerate(sorted(lengths.items())):
        write_trajectory(root / "poses" / f"{seq}.txt", Trajectory(car_poses(n, seed=100 + k, speed=speed)), "kitti")
    return root


def write_source(root: Path, source: str, seqs: dict[str, list[tuple[int, int]]], speed: float = 0.05) -> Path:
    """An imported source: ``NN.txt`` (kitti-indexed, frames of the segments only) and ``segments.json``."""
    src = root / source
    for k, (seq, spans) in enumerate(sorted(seqs.items())):
        frames, poses = [], []
        for j, (first, last) in enumerate(spans):
            G = car_poses(last - first + 1, seed=200 + 10 * k + j, speed=speed)
            G[:, :3, 3] += 1000.0 * (j + 1)                 # a far jump between segments (a re-initialisation)
            frames += list(range(first, last + 1))
            poses.append(G)
        write_trajectory(src / f"{seq}.txt", Trajectory(np.concatenate(poses), frames=np.array(frames)),
                         "kitti-indexed")
    (src / "segments.json").write_text(json.dumps({s: [list(p) for p in sp] for s, sp in seqs.items()}))
    return src


def write_pretrain(directory: Path, steps: dict[str, float], gt_step: float = 1.0) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for system, step in steps.items():
        (directory / f"{system}.json").write_text(json.dumps({"median_step_m": step, "gt_median_step_m": gt_step}))
    return directory


def tiny_params(variants: dict, **train) -> PPnetParams:
    t = {"epochs": 2, "batch_size": 32, "val_block": 40, "progress": False, **train}
    return parse_ppnet_params({"train": t, "variants": variants})


def windows_of(lengths=(100, 90, 110), centralize=True, speed=1.0) -> WindowSet:
    segs = [Segment(f"gt/{i:02d}", f"{i:02d}", car_poses(n, seed=i, speed=speed)) for i, n in enumerate(lengths)]
    return make_windows(segs, 20, centralize)


# --------------------------------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------------------------------

def test_state_dict_keys_and_shapes_are_the_released_ones():
    model = PPNet()
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert shapes == {
        "lstm.weight_ih_l0": (32, 6), "lstm.weight_hh_l0": (32, 8), "lstm.bias_ih_l0": (32,),
        "lstm.bias_hh_l0": (32,), "fn_mean.weight": (6, 160), "fn_mean.bias": (6,),
        "fn_variance.weight": (6, 160), "fn_variance.bias": (6,),
    }
    assert shapes == state_dict_shapes()
    assert model.lstm.batch_first and model.lstm.num_layers == 1
    mean, logvar = model(torch.zeros(5, 20, 6))
    assert mean.shape == (5, 6) and logvar.shape == (5, 6)
    other = PPNet(seq_len=10, hidden=4, layers=2)
    assert {k: tuple(v.shape) for k, v in other.state_dict().items()} == state_dict_shapes(10, 4, 2)
    with pytest.raises(ValueError, match="expected input"):
        model(torch.zeros(5, 19, 6))


def test_forward_uses_the_whole_output_sequence():
    """The heads read all 20 LSTM outputs: changing the first input changes the prediction."""
    torch.manual_seed(0)
    model = PPNet().eval()
    x = torch.randn(1, 20, 6)
    y = x.clone()
    y[0, 0] += 1.0
    with torch.no_grad():
        assert not torch.allclose(model(x)[0], model(y)[0])
        # the heads are affine in the flattened LSTM outputs (no activation)
        out, _ = model.lstm(x)
        flat = out.reshape(1, -1)
        ref = flat @ model.fn_mean.weight.T + model.fn_mean.bias
        assert torch.allclose(model(x)[0], ref)


def test_loss_is_equation_2():
    mean = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.01, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    logvar = torch.tensor([[-1.0] * 6, [0.5, -0.5, 0.0, 1.0, -2.0, 0.3]])
    y = torch.tensor([[0.0, 0.2, 0.5, 0.0, 0.0, 0.0], [0.0] * 6])
    got = float(ppnet_loss(mean, logvar, y, gamma=0.1, k=0.5))
    want = np.mean([0.1 * float(logvar[i].sum()) + math.sqrt(float(((y[i] - mean[i]) ** 2 / logvar[i].exp()).sum()))
                    for i in range(2)])
    assert got == pytest.approx(want, rel=1e-6)


# --------------------------------------------------------------------------------------------------------------
# centralization and pseudo labels
# --------------------------------------------------------------------------------------------------------------

def _random_rel(b: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(0, 0.8, (b, 19, 3)), rng.normal(0, 0.3, (b, 19, 3))], -1)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_centralize_relative_matches_direct_matrices(kind):
    rel = _random_rel(7)
    G = geo.relative_to_absolute(geo.vec_to_se3(rel))                  # [7, 20, 4, 4], G_0 = I
    direct = geo.se3_to_vec(np.linalg.inv(G[:, 10])[:, None] @ G)      # T_{centre<-frame}
    got = centralize_relative(rel if kind == "numpy" else torch.tensor(rel))
    got = got if kind == "numpy" else got.numpy()
    assert got.shape == (7, 20, 6)
    np.testing.assert_allclose(got, direct, atol=1e-10)
    assert np.all(got[:, 10] == 0.0)
    # without centralization: relative to the first frame
    first = window_inputs(rel if kind == "numpy" else torch.tensor(rel), centralize=False)
    first = first if kind == "numpy" else first.numpy()
    np.testing.assert_allclose(first, geo.se3_to_vec(G), atol=1e-10)


def test_training_windows_equal_phase3_inputs():
    """Windows cut from absolute poses equal what centralize_relative builds from the relative motions."""
    G = car_poses(60, seed=3)
    ws = make_windows([Segment("s", "00", G)], 20, centralize=True)
    rel = geo.se3_to_vec(geo.absolute_to_relative(G))                # rel[k-1] = motion k-1 -> k
    for s in (0, 17, len(ws) - 1):
        np.testing.assert_allclose(centralize_relative(rel[None, s:s + 19])[0], ws.inputs[s], atol=1e-9)
        T = np.linalg.inv(G[s + 10]) @ G[s + 20]
        np.testing.assert_allclose(ws.targets[s], geo.se3_to_vec(T), atol=1e-9)
        np.testing.assert_allclose(ws.refs[s], G[s + 10])


def _hand_set_model(target_vec: np.ndarray, logvar: float = -8.0) -> PPNet:
    model = PPNet().double()
    with torch.no_grad():
        for head in (model.fn_mean, model.fn_variance):
            head.weight.zero_()
        model.fn_mean.bias.copy_(torch.tensor(target_vec))
        model.fn_variance.bias.fill_(logvar)
    return model.eval()


@pytest.mark.parametrize("centralize", [True, False])
def test_pseudo_label_recovers_constant_velocity(centralize):
    v = np.array([0.05, -0.01, 1.2, 0.003, 0.04, -0.002])          # one constant motion per frame
    rel = np.tile(v, (3, 19, 1))
    # a PPnet that predicts the constant-velocity target: T_{ref<-t} = SE(v)^(20 - ref)
    ref = 10 if centralize else 0
    target = geo.se3_to_vec(np.linalg.matrix_power(geo.vec_to_se3(v), 20 - ref))
    model = _hand_set_model(target, logvar=-8.0)
    with torch.no_grad():
        label, u = pseudo_label(model, torch.tensor(rel), centralize=centralize)
    np.testing.assert_allclose(label.numpy(), np.tile(v, (3, 1)), atol=1e-9)
    np.testing.assert_allclose(u.numpy(), 6 * math.exp(-8.0), rtol=1e-12)
    # and a wrong prediction gives the motion it implies: a target 0.5 m further ahead along the last pose's z
    shifted = geo.vec_to_se3(v) @ geo.make_se3(np.eye(3), [0, 0, 0.5])
    T_prev = np.linalg.matrix_power(geo.vec_to_se3(v), 19 - ref)
    model = _hand_set_model(geo.se3_to_vec(T_prev @ shifted))
    with torch.no_grad():
        label, _ = pseudo_label(model, torch.tensor(rel), centralize=centralize)
    np.testing.assert_allclose(label.numpy()[0], geo.se3_to_vec(shifted), atol=1e-9)


def test_pseudo_label_is_differentiable_and_checks_length():
    rel = torch.tensor(_random_rel(4, seed=1) * 0.1, dtype=torch.float32, requires_grad=True)
    rel.data[:, :, :3] = 0.0                                   # includes an exact-identity motion direction
    model = PPNet()
    label, u = pseudo_label(model, rel)
    (label.sum() + u.sum()).backward()
    assert label.shape == (4, 6) and u.shape == (4,)
    assert torch.isfinite(rel.grad).all()
    with pytest.raises(ValueError, match="19 relative"):
        pseudo_label(model, torch.zeros(2, 18, 6))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (phase 3 may run PPnet on the GPU)")
def test_pseudo_label_on_cuda_matches_cpu():
    torch.manual_seed(0)
    model = PPNet().eval()
    rel = torch.tensor(_random_rel(12, seed=2) * 0.1, dtype=torch.float32)
    with torch.no_grad():
        cpu = pseudo_label(model, rel)
        gpu = pseudo_label(model.cuda(), rel.cuda())
    for a, b in zip(cpu, gpu):
        assert b.device.type == "cuda"
        torch.testing.assert_close(b.cpu(), a, rtol=1e-4, atol=1e-5)


def test_confidence_in_log_space():
    assert confidence(0.0) == 1.0
    assert confidence(1e-4) == pytest.approx(1000 ** (-1000 * 1e-4), rel=1e-12)
    u = torch.tensor([0.0, 2.7e-5, 1.0, 1e6])
    c = confidence(u)
    assert torch.all(torch.isfinite(c)) and c[-1] == 0.0 and c[1] > 0.825 > float(confidence(2.9e-5))
    np.testing.assert_allclose(confidence(np.array([1e-5])), [1000 ** -0.01])
    assert float(uncertainty(torch.zeros(2, 6))[0]) == 6.0


# --------------------------------------------------------------------------------------------------------------
# windows, segments, splits, scales
# --------------------------------------------------------------------------------------------------------------

def test_windows_never_cross_segment_boundaries(tmp_path):
    spans = {"11": [(0, 59), (80, 139), (140, 150)], "12": [(5, 74)]}
    write_source(tmp_path / "traj", "slam", spans)
    segs, skipped = load_segments([SetupEntry("slam", ["11", "12"])], tmp_path / "none", tmp_path / "traj")
    assert skipped == [] and [len(s.poses) for s in segs] == [60, 60, 11, 70]
    ws = make_windows(segs, 20, centralize=True)
    assert len(ws) == (60 - 20) + (60 - 20) + 0 + (70 - 20)
    for g, s in zip(ws.group, ws.start):
        seg = segs[g]
        assert seg.first_frame <= s and s + 20 <= seg.first_frame + len(seg.poses) - 1
    # the 1000 m jumps between segments never enter a window
    assert np.abs(ws.inputs[..., :3]).max() < 5.0 and np.abs(ws.targets[:, :3]).max() < 5.0


def test_missing_sequences_are_skipped_with_a_warning_and_none_left_is_an_error(tmp_path, caplog):
    write_source(tmp_path / "traj", "slam", {"11": [(0, 59)]})
    segs, skipped = load_segments([SetupEntry("slam", ["11", "14"])], tmp_path, tmp_path / "traj")
    assert [r.levelname for r in caplog.records if "slam/14" in r.getMessage()] == ["WARNING"]
    assert len(segs) == 1 and len(skipped) == 1
    params = tiny_params({"v": {"setup": [{"source": "slam", "sequences": ["14", "15"]}],
                                "scale_augmentation": False}})
    write_gt_root(tmp_path / "gt", {"09": 40})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetError, match="no training windows"):
            run_variant("v", params, 0, tmp_path / "gt", ["09"], tmp_path / "traj", tmp_path / "pre")
    with pytest.raises(DatasetError, match="run the import stage"):
        load_segments([SetupEntry("other", ["11"])], tmp_path, tmp_path / "traj")


def test_bad_segments_are_reported_with_the_file(tmp_path):
    src = write_source(tmp_path, "slam", {"11": [(0, 59)]})
    (src / "segments.json").write_text(json.dumps({"11": [[0, 70]]}))           # frames 60..70 are absent
    with pytest.raises(DatasetError, match=r"11\.txt.*lacks frame 60 and 10 more"):
        load_segments([SetupEntry("slam", ["11"])], tmp_path, tmp_path)
    (src / "segments.json").write_text(json.dumps({"11": [[10, 5]]}))
    with pytest.raises(FormatError, match="segments.json.*first <= last"):
        load_segments([SetupEntry("slam", ["11"])], tmp_path, tmp_path)
    (src / "segments.json").write_text("{not json")
    with pytest.raises(FormatError, match="segments.json"):
        load_segments([SetupEntry("slam", ["11"])], tmp_path, tmp_path)


def test_ground_truth_through_the_kitti_reader(tmp_kitti, caplog):
    root = tmp_kitti(sequences={"00": 30, "09": 25}, gt=("00", "09"))
    segs, skipped = load_segments([SetupEntry("ground_truth", ["00", "09", "01"])], root)
    assert [r.levelname for r in caplog.records if "ground_truth/01" in r.getMessage()] == ["WARNING"]
    assert [s.name for s in segs] == ["ground_truth/00", "ground_truth/09"] and len(skipped) == 1
    assert len(make_windows(segs, 20)) == 10 + 5


def test_split_is_deterministic_by_blocks_without_shared_frames():
    ws = windows_of()
    tr, va = split_windows(ws, val_every=4, val_block=30)
    tr2, va2 = split_windows(ws, val_every=4, val_block=30)
    assert np.array_equal(tr, tr2) and np.array_equal(va, va2)
    assert len(va) > 0 and len(tr) > len(va)
    assert np.all(np.diff(va) >= 1)
    for i in va:                                    # no training window shares a frame with a validation window
        same = ws.group[tr] == ws.group[i]
        assert np.all(np.abs(ws.start[tr][same] - ws.start[i]) > 20)
    with pytest.raises(DatasetError, match="too few"):
        split_windows(ws.subset(np.arange(3)), val_every=10)


def test_scale_windows_and_ranges(tmp_path):
    ws = windows_of((40,))
    s = scale_windows(ws, 3.0)
    np.testing.assert_allclose(s.inputs[..., :3], 3 * ws.inputs[..., :3])
    np.testing.assert_array_equal(s.inputs[..., 3:], ws.inputs[..., 3:])
    np.testing.assert_allclose(s.targets[:, :3], 3 * ws.targets[:, :3])
    assert auto_scale_range({"a": 0.1, "b": 0.3}, 1.0) == pytest.approx((0.05, 0.6))
    pre = write_pretrain(tmp_path / "pre", {"monodepth2": 0.04, "scdepth": 0.08}, gt_step=1.0)
    metrics = read_pretrain_metrics(pre, ["monodepth2", "scdepth"])
    v = parse_ppnet_params({"variants": {"a": {"setup": [{"source": "x", "sequences": ["00"]}]}}}).variants["a"]
    assert resolve_scale_range(v, 0.02, metrics) == pytest.approx((1.0, 8.0))
    assert system_scales(metrics) == pytest.approx({"monodepth2": 0.04, "scdepth": 0.08})
    with pytest.raises(DatasetError, match=r"pre/other\.json"):
        read_pretrain_metrics(pre, ["other"])
    (pre / "bad.json").write_text(json.dumps({"median_step_m": -1}))
    with pytest.raises(FormatError, match="bad.json.*median_step_m"):
        read_pretrain_metrics(pre, ["bad"])


def test_params_are_strict():
    with pytest.raises(ParamsError, match="unknown key 'centralise'"):
        parse_ppnet_params({"variants": {"a": {"setup": [{"source": "x", "sequences": ["00"]}],
                                               "centralise": True}}})
    with pytest.raises(ParamsError, match="scale_range"):
        parse_ppnet_params({"variants": {"a": {"setup": [{"source": "x", "sequences": ["00"]}],
                                               "scale_range": [2.0, 1.0]}}})
    with pytest.raises(ParamsError, match="missing required key 'setup'"):
        parse_ppnet_params({"variants": {"a": {}}})
    from motionhint.config import load_params

    p = parse_ppnet_params(load_params(REPO / "params.yaml")["ppnet"])
    assert set(p.variants) == {"ground_truth", "paired", "unpaired", "unpaired_no_centralization",
                               "unpaired_no_scale_aug"}
    assert not p.variants["unpaired_no_centralization"].centralize
    assert not p.variants["unpaired_no_scale_aug"].scale_augmentation


# --------------------------------------------------------------------------------------------------------------
# training and evaluation
# --------------------------------------------------------------------------------------------------------------

def _train(seed: int, epochs: int = 2, scale=(0.5, 2.0)):
    ws = windows_of()
    tr, va = split_windows(ws, val_every=4, val_block=30)
    p = tiny_params({}, epochs=epochs)
    return train_ppnet(ws.subset(tr), ws.subset(va), p.model, p.train, scale, seed=seed, progress=False)


def test_training_is_deterministic_with_the_seed():
    a, b, c = _train(3), _train(3), _train(4)
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a.history == b.history
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_a_tiny_training_reduces_the_loss_and_keeps_the_best_epoch():
    res = _train(0, epochs=6, scale=None)
    val = [h["val_loss"] for h in res.history]
    assert val[-1] < val[0] - 0.5
    assert res.best_val_loss == min(val) and res.history[res.best_epoch - 1]["val_loss"] == res.best_val_loss
    # the returned model is the best epoch's one
    ws = windows_of()
    _, va = split_windows(ws, val_every=4, val_block=30)
    v = ws.subset(va)
    loss = _batched_loss(res.model, to_tensor(v.inputs), to_tensor(v.targets), 0.1, 0.5)
    assert loss == pytest.approx(res.best_val_loss, rel=1e-5)


def test_constant_velocity_model_is_exact_on_constant_motion():
    v = np.array([0.02, 0.0, 1.0, 0.0, 0.03, 0.0])
    G = geo.relative_to_absolute(geo.vec_to_se3(np.tile(v, (40, 1))))
    ws = make_windows([Segment("c", "09", G)], 20)
    summary, arrays = evaluate_windows(PPNet(), ws, factor=2.0)
    assert summary["cv_trans_err_m"] < 1e-9 and summary["cv_rot_err_deg"] < 1e-6
    assert summary["trans_err_m"] > 0.1 and summary["windows"] == 21
    assert arrays["u"].shape == (21,)


def test_run_variant_metrics_and_checkpoint_roundtrip(tmp_path):
    gt = write_gt_root(tmp_path / "gt", {"09": 80, "10": 60})
    write_source(tmp_path / "traj", "slam", {"11": [(0, 119)], "12": [(0, 99), (110, 199)]}, speed=0.05)
    pre = write_pretrain(tmp_path / "pre", {"monodepth2": 0.03, "scdepth": 0.06}, gt_step=1.0)
    params = tiny_params({"u": {"setup": [{"source": "slam", "sequences": ["11", "12"]}], "scale_range": "auto"}},
                         epochs=2, val_every=4)
    res = run_variant("u", params, 0, gt, ["09", "10"], tmp_path / "traj", pre)
    m = res.metrics
    for key in ("trans_err_m", "rot_err_deg", "nll", "pass_rate", "spearman_u_trans_err", "kept_trans_err_m",
                "rejected_trans_err_m", "cv_trans_err_m", "cv_rot_err_deg", "scale_range_used", "scales",
                "per_sequence", "reference_scale", "train_windows", "best_epoch", "threshold"):
        assert key in m, key
    assert set(m["scales"]) == {"x0_5", "x2", "monodepth2", "scdepth"}
    assert set(m["per_sequence"]) == {"09", "10"} and m["windows"] == 60 + 40
    step = m["train_median_step"]
    assert m["scale_range_used"] == pytest.approx([0.5 * 0.03 / step, 2 * 0.06 / step])
    assert m["scales"]["monodepth2"]["factor"] == pytest.approx(0.03)
    # constant velocity does not depend on the scale; its errors are in metres at every scale
    assert m["scales"]["x2"]["cv_trans_err_m"] == pytest.approx(m["cv_trans_err_m"], rel=1e-9)
    json.dumps(m, allow_nan=False)
    assert res.info["centralize"] is True and res.info["scale_range_used"] == m["scale_range_used"]

    save_ppnet(tmp_path / "model", res.model, res.info)
    assert 8_000 < (tmp_path / "model" / "ppnet.pth").stat().st_size < 16_000
    info = read_ppnet_info(tmp_path / "model")
    assert info["centralize"] is True and info["seq_len"] == 20 and info["centre_index"] == 10
    loaded = load_ppnet(tmp_path / "model")
    x = torch.randn(3, 20, 6)
    with torch.no_grad():
        assert torch.equal(loaded(x)[0], res.model(x)[0])


def test_bad_checkpoints_raise_checkpoint_errors(tmp_path):
    good = tmp_path / "good.pth"
    model = PPNet()
    torch.save(model.state_dict(), good)
    assert isinstance(load_ppnet(good), PPNet)                     # no ppnet.json: shape from tensors
    torch.save({f"module.{k}": v for k, v in model.state_dict().items()}, tmp_path / "dp.pth")
    load_ppnet(tmp_path / "dp.pth")

    def bad(name, obj=None, raw=None):
        p = tmp_path / name
        if raw is not None:
            p.write_bytes(raw)
        else:
            torch.save(obj, p)
        with pytest.raises(CheckpointError) as e:
            load_ppnet(p)
        assert name in str(e.value)
        return str(e.value)

    sd = model.state_dict()
    assert "missing fn_variance.bias" in bad("keys.pth", {k: v for k, v in sd.items() if k != "fn_variance.bias"})
    assert "unexpected extra" in bad("extra.pth", {**sd, "extra": torch.zeros(1)})
    assert "fn_variance.weight: shape [6, 150]" in bad("shape.pth", {**sd, "fn_variance.weight": torch.zeros(6, 150)})
    assert "cannot read" in bad("trunc.pth", raw=good.read_bytes()[: good.stat().st_size // 2])
    assert "cannot read" in bad("text.pth", raw=b"not a checkpoint at all")
    assert "state dict of tensors" in bad("ints.pth", {"lstm.weight_hh_l0": 3})
    assert "non-finite" in bad("nan.pth", {**sd, "fn_mean.bias": torch.full((6,), float("nan"))})
    with pytest.raises(CheckpointError, match="not found"):
        load_ppnet(tmp_path / "absent.pth")


# --------------------------------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_stage_writes_model_metrics_and_figure(tmp_path):
    gt = write_gt_root(tmp_path / "data" / "gt", {"00": 120, "01": 100, "09": 70, "10": 50})
    params = {
        "seed": 1,
        "dataset": {"root": str(gt), "train_sequences": ["00", "01"], "test_sequences": ["09", "10"]},
        "ppnet": {"train": {"epochs": 2, "batch_size": 32, "val_every": 4, "val_block": 40, "progress": False},
                  "variants": {"gt": {"setup": [{"source": "ground_truth", "sequences": ["00", "01"]}],
                                      "scale_range": [0.5, 2.0]}}},
    }
    import yaml

    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    env = {**os.environ, "MOTIONHINT_TRACKING": "0"}
    cmd = [sys.executable, str(REPO / "stages" / "ppnet.py"), "--variant", "gt"]
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "constant velocity" in r.stdout
    assert (tmp_path / "models/ppnet/gt/ppnet.pth").is_file()
    info = json.loads((tmp_path / "models/ppnet/gt/ppnet.json").read_text())
    assert info["scale_range_used"] == [0.5, 2.0] and info["centralize"] is True
    m = json.loads((tmp_path / "metrics/ppnet/gt.json").read_text())
    assert m["variant"] == "gt" and m["scale_range_used"] == [0.5, 2.0] and "cv_trans_err_m" in m
    png = (tmp_path / "reports/figures/ppnet_gt.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    load_ppnet(tmp_path / "models/ppnet/gt")



def test_stage_reports_bad_input_with_status_2(tmp_path, capsys):
    import stages.ppnet as stage

    params = tmp_path / "params.yaml"
    params.write_text("seed: 0\ndataset: {root: nowhere, test_sequences: ['09']}\n"
                      "ppnet:\n  variants:\n    a: {setup: [{source: ground_truth, sequences: ['00']}]}\n")
    assert stage.main(["--variant", "nope", "--params", str(params)]) == 2
    assert "no variant 'nope'" in capsys.readouterr().err
    params.write_text(params.read_text().replace("setup:", "stup:"))
    assert stage.main(["--variant", "a", "--params", str(params)]) == 2
    assert "unknown key 'stup'" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------------
# real data
# --------------------------------------------------------------------------------------------------------------

def test_ground_truth_setup_on_real_kitti(shared_data):
    root = shared_data / "kitti_odometry"
    params = tiny_params({"gt": {"setup": [{"source": "ground_truth", "sequences": [f"{i:02d}" for i in range(9)]}],
                                 "scale_augmentation": False}}, epochs=1, batch_size=256, val_block=250)
    res = run_variant("gt", params, 0, root, ["09", "10"])
    m = res.metrics
    assert m["windows"] == (1591 - 20) + (1201 - 20)              # KITTI 09 and 10
    assert m["train_windows"] + m["val_windows"] <= sum(n - 20 for n in
                                                        (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071))
    assert 0.8 < m["train_median_step"] < 1.2 and m["reference_scale"] == 1.0
    # a constant-velocity model is a strong baseline at 10 Hz: about a centimetre per step
    assert 0.005 < m["cv_trans_err_m"] < 0.03
    assert res.history[0]["val_loss"] < 5.0 and math.isfinite(m["trans_err_m"])


def test_spearman_equals_scipys_with_ties_and_refuses_degenerate_input():
    from scipy.stats import rankdata, spearmanr

    from motionhint.ppnet.evaluate import average_ranks, spearman

    rng = np.random.default_rng(4)
    for n in (3, 7, 50, 400):
        a = rng.integers(0, 6, n).astype(float)          # many ties
        b = a * 0.3 + rng.normal(size=n)
        b[: n // 3] = np.round(b[: n // 3])
        np.testing.assert_array_equal(average_ranks(a), rankdata(a))
        assert spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    assert spearman(np.arange(5.0), -np.arange(5.0)) == pytest.approx(-1.0)
    assert spearman(np.ones(5), np.arange(5.0)) is None
    assert spearman(np.arange(2.0), np.arange(2.0)) is None
    assert spearman(np.array([1.0, np.nan, 3.0, 4.0]), np.arange(4.0)) is None
