"""PPnet's recipe switches: step normalisation, the constant-velocity residual, the lr schedule; the released
weights in the paper's form; a short training on the real KITTI ground truth."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from motionhint import geometry as geo
from motionhint.errors import CheckpointError, ParamsError
from motionhint.ppnet.checkpoints import load_ppnet, save_ppnet
from motionhint.ppnet.data import GROUND_TRUTH, load_segments
from motionhint.ppnet.evaluate import constant_velocity, evaluate_windows
from motionhint.ppnet.labels import pseudo_label, window_inputs
from motionhint.ppnet.model import STATE_DICT_KEYS, PPNet, step_features, window_scale
from motionhint.ppnet.params import ModelParams, SetupEntry, TrainParams, parse_ppnet_params
from motionhint.ppnet.train import _batched_loss, epoch_lr, mirror_windows, train_ppnet
from motionhint.ppnet.windows import Segment, make_windows, split_windows

REPO = Path(__file__).resolve().parents[1]
RELEASED = REPO.parent / "shared" / "ppnet_authors"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def car_windows(n: int = 16, seed: int = 0) -> torch.Tensor:
    """``n`` centred windows (float64) of a car-like motion with varying speed and yaw rate."""
    rng = np.random.default_rng(seed)
    rel = np.zeros((n, 19, 6))
    rel[..., 2] = rng.uniform(0.3, 1.5, (n, 1)) * (1 + 0.2 * np.sin(np.arange(19) / 4.0 + rng.uniform(0, 6, (n, 1))))
    rel[..., 4] = rng.uniform(-0.05, 0.05, (n, 1)) + 0.01 * rng.standard_normal((n, 19))
    rel[..., 0] = 0.02 * rng.standard_normal((n, 19))
    rel[..., 3] = 0.003 * rng.standard_normal((n, 19))
    return torch.from_numpy(window_inputs(rel, centralize=True))


def scaled(x: torch.Tensor, f: float) -> torch.Tensor:
    return torch.cat([x[..., :3] * f, x[..., 3:]], -1)


def model_of(seed: int = 0, **form) -> PPNet:
    torch.manual_seed(seed)
    return PPNet(**form).double().eval()


# --------------------------------------------------------------------------------------------------------------
# the switches' numerics
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("residual,features", [("none", "poses"), ("constant_velocity", "poses"),
                                               ("constant_velocity", "steps"), ("constant_velocity_local", "steps"),
                                               ("constant_velocity_local", "poses")])
def test_step_normalisation_is_exactly_scale_invariant(residual, features):
    """Translations x f -> predicted translation x f, translation variance x f^2, rotation and its variance as is."""
    model = model_of(input_norm="step", residual=residual, features=features)
    x = car_windows()
    with torch.no_grad():
        m1, lv1 = model(x)
        for f in (1 / 70, 0.01, 3.0, 1e3):
            mf, lvf = model(scaled(x, f))
            torch.testing.assert_close(mf[:, :3], m1[:, :3] * f, rtol=1e-10, atol=0)
            torch.testing.assert_close(mf[:, 3:], m1[:, 3:], rtol=1e-10, atol=1e-14)
            torch.testing.assert_close(lvf[:, :3].exp(), lv1[:, :3].exp() * f * f, rtol=1e-10, atol=0)
            torch.testing.assert_close(lvf[:, 3:], lv1[:, 3:], rtol=0, atol=1e-10)
    # the paper's form is not: its output has an absolute floor
    paper = model_of()
    with torch.no_grad():
        a, _ = paper(x)
        b, _ = paper(scaled(x, 0.01))
    assert not torch.allclose(b[:, :3], a[:, :3] * 0.01, rtol=1e-3)


def test_step_normalisation_feeds_the_lstm_unit_steps():
    """The LSTM sees the window divided by its mean step length, whatever the input's scale."""
    model = model_of(input_norm="step")
    x = car_windows()
    s = window_scale(x)
    steps = torch.linalg.vector_norm(x[:, 1:, :3] - x[:, :-1, :3], dim=-1)
    torch.testing.assert_close(s, steps.mean(-1))
    seen = []
    handle = model.lstm.register_forward_hook(lambda mod, inp, out: seen.append(inp[0]))
    with torch.no_grad():
        model(scaled(x, 0.02))
    handle.remove()
    torch.testing.assert_close(seen[0][..., :3], x[..., :3] / s[:, None, None])
    torch.testing.assert_close(seen[0][..., 3:], x[..., 3:])
    # a standing camera (all steps zero) stays finite
    with torch.no_grad():
        m, lv = model(torch.zeros(2, 20, 6, dtype=torch.float64))
    assert torch.isfinite(m).all() and torch.isfinite(lv).all()


def test_constant_velocity_residual_starts_at_constant_velocity():
    """With zero heads the prediction is the constant-velocity pose, equal to the numpy reference."""
    model = model_of(input_norm="step", residual="constant_velocity")
    with torch.no_grad():
        model.fn_mean.weight.zero_()
        model.fn_mean.bias.zero_()
    x = car_windows()
    with torch.no_grad():
        mean, _ = model(x)
    cv = geo.se3_to_vec(constant_velocity(x.numpy()))
    np.testing.assert_allclose(mean.numpy(), cv, rtol=0, atol=1e-10)
    # and that pose is the last one moved by the last motion again
    last, prev = geo.vec_to_se3(x[:, -1].numpy()), geo.vec_to_se3(x[:, -2].numpy())
    np.testing.assert_allclose(geo.invert_se3(last) @ geo.vec_to_se3(cv), geo.invert_se3(prev) @ last, atol=1e-10)


@pytest.mark.parametrize("input_norm", ["none", "step"])
def test_validation_loss_with_cached_step_features_is_bit_identical(input_norm):
    """Training computes the validation windows' step features once: the loss equals the uncached one exactly."""
    model = model_of(input_norm=input_norm, residual="constant_velocity", features="steps").float()
    x = scaled(car_windows(23, seed=3), 1 / 70).to(torch.float32)
    y = x[:, -1] + 0.01
    cached = model.lstm_inputs(x)
    for batch in (5, 8192):
        assert _batched_loss(model, x, y, 2.0, 1.0, batch, steps=cached) == _batched_loss(model, x, y, 2.0, 1.0, batch)


def test_step_features_are_the_frame_to_frame_motions():
    """features: steps feeds the LSTM inv(T_{k-1}) T_k (rotation as sin(angle) * axis), zeros first."""
    model = model_of(input_norm="step", residual="constant_velocity", features="steps")
    x = car_windows()
    s = window_scale(x).numpy()
    seen = []
    handle = model.lstm.register_forward_hook(lambda mod, inp, out: seen.append(inp[0]))
    with torch.no_grad():
        model(x)
    handle.remove()
    T = geo.vec_to_se3(x.numpy())
    rel = geo.invert_se3(T[:, :-1]) @ T[:, 1:]
    f = seen[0].numpy()
    np.testing.assert_array_equal(f[:, 0], 0.0)
    np.testing.assert_allclose(f[:, 1:, :3], rel[..., :3, 3] / s[:, None, None], atol=1e-12)
    angle = geo.rotation_angle(rel[..., :3, :3])
    np.testing.assert_allclose(f[:, 1:, 3:], geo.matrix_to_axis_angle(rel[..., :3, :3]) *
                               (np.sin(angle) / np.where(angle > 0, angle, 1.0))[..., None], atol=1e-12)
    # what training caches is what the forward pass computes, at any scale of the inputs
    cached = model.lstm_inputs(scaled(x, 1 / 70))
    torch.testing.assert_close(cached, seen[0], rtol=0, atol=1e-12)
    with torch.no_grad():
        for a, b in zip(model(x), model(x, cached)):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert model_of(input_norm="step").lstm_inputs(x) is None
    # the motions do not depend on the window's reference frame
    rel_in = np.zeros((3, 19, 6))
    rel_in[..., 2] = 1.0 + 0.2 * np.arange(19) / 19
    rel_in[..., 4] = 0.03
    a = step_features(torch.from_numpy(window_inputs(rel_in, centralize=True)))
    b = step_features(torch.from_numpy(window_inputs(rel_in, centralize=False)))
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("features", ["poses", "steps"])
def test_local_residual_corrects_in_the_predicted_cameras_frame(features):
    """constant_velocity_local: zero heads give constant velocity; a head of [0, 0, d, 0, 0, 0] moves that
    pose d * s along its own optical axis; with step features the prediction does not depend on the
    window's reference frame."""
    model = model_of(input_norm="step", residual="constant_velocity_local", features=features)
    x = car_windows()
    with torch.no_grad():
        model.fn_mean.weight.zero_()
        model.fn_mean.bias.zero_()
        mean, _ = model(x)
        cv = constant_velocity(x.numpy())
        np.testing.assert_allclose(mean.numpy(), geo.se3_to_vec(cv), rtol=0, atol=1e-10)
        model.fn_mean.bias[2] = 0.1
        moved, _ = model(x)
    s = window_scale(x).numpy()
    np.testing.assert_allclose(moved[:, :3].numpy(), cv[:, :3, 3] + 0.1 * s[:, None] * cv[:, :3, 2], atol=1e-10)
    np.testing.assert_allclose(moved[:, 3:].numpy(), mean[:, 3:].numpy(), atol=1e-12)
    if features == "steps":
        model = model_of(3, input_norm="step", residual="constant_velocity_local", features="steps")
        rng = np.random.default_rng(4)
        rel = np.zeros((5, 19, 6))
        rel[..., 2] = 1.0 + 0.1 * rng.standard_normal((5, 19))
        rel[..., 3:] = 0.02 * rng.standard_normal((5, 19, 3))
        xc = torch.from_numpy(window_inputs(rel, centralize=True))
        xs = torch.from_numpy(window_inputs(rel, centralize=False))
        with torch.no_grad():
            pc, _ = model(xc)
            ps, _ = model(xs)
        to_centre = geo.invert_se3(geo.vec_to_se3(xs[:, 10].numpy()))
        np.testing.assert_allclose(geo.vec_to_se3(pc.numpy()), to_centre @ geo.vec_to_se3(ps.numpy()), atol=1e-10)


def test_pseudo_label_confidence_scales_with_the_system():
    """Phase 3 through the model: labels scale with the SSM-VO's scale, u by f^2 in translation."""
    model = model_of(input_norm="step", residual="constant_velocity").float()
    rng = np.random.default_rng(3)
    rel = np.zeros((4, 19, 6))
    rel[..., 2] = 1.0 + 0.1 * rng.standard_normal((4, 19))
    rel[..., 4] = 0.02 * rng.standard_normal((4, 19))
    rel = torch.from_numpy(rel)
    with torch.no_grad():
        lab1, _ = pseudo_label(model, rel)
        small = rel.clone()
        small[..., :3] /= 70
        lab2, _ = pseudo_label(model, small)
    torch.testing.assert_close(lab2[:, :3], lab1[:, :3] / 70, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(lab2[:, 3:], lab1[:, 3:], rtol=1e-4, atol=1e-6)


def test_cosine_schedule():
    tp = TrainParams(epochs=11, lr=1e-3, lr_schedule="cosine", lr_final=0.01)
    lrs = [epoch_lr(tp, e) for e in range(1, 12)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-5) and lrs[5] == pytest.approx(0.505e-3)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    flat = dataclasses.replace(tp, lr_schedule="constant")
    assert {epoch_lr(flat, e) for e in range(1, 12)} == {1e-3}


def test_params_reject_unknown_forms():
    with pytest.raises(ParamsError, match="input_norm"):
        parse_ppnet_params({"model": {"input_norm": "window"}})
    with pytest.raises(ParamsError, match="residual"):
        parse_ppnet_params({"model": {"residual": "cv"}})
    with pytest.raises(ParamsError, match="features"):
        parse_ppnet_params({"model": {"features": "velocities"}})
    with pytest.raises(ParamsError, match="lr_schedule"):
        parse_ppnet_params({"train": {"lr_schedule": "step"}})
    with pytest.raises(ParamsError, match="lr_final"):
        parse_ppnet_params({"train": {"lr_final": 0.0}})
    p = parse_ppnet_params({"model": {"input_norm": "step", "residual": "constant_velocity"}})
    assert p.model.input_norm == "step" and p.model.residual == "constant_velocity"


# --------------------------------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("residual,features", [("constant_velocity", "poses"), ("constant_velocity_local", "steps")])
def test_round_trip_records_the_form(tmp_path, residual, features):
    model = model_of(5, input_norm="step", residual=residual, features=features).float()
    save_ppnet(tmp_path / "m", model, {"centralize": True, "scale_range_used": None})
    info = json.loads((tmp_path / "m" / "ppnet.json").read_text())
    assert info["input_norm"] == "step" and info["residual"] == residual and info["features"] == features
    back = load_ppnet(tmp_path / "m")
    assert back.input_norm == "step" and back.residual == residual and back.features == features
    x = car_windows().float()
    with torch.no_grad():
        for a, b in zip(model(scaled(x, 0.03)), back(scaled(x, 0.03))):
            assert torch.equal(a, b)
    # the same weights in the paper's form answer differently: the form is part of the checkpoint
    paper = PPNet()
    paper.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert not torch.allclose(paper(x)[0], back(x)[0])
    for key, bad in (("input_norm", "median"), ("features", "flow")):
        (tmp_path / "m" / "ppnet.json").write_text(json.dumps({**info, key: bad}))
        with pytest.raises(CheckpointError, match=key):
            load_ppnet(tmp_path / "m")


def test_released_weights_load_in_the_papers_form():
    path = RELEASED / "ppnet_origin_gt.pth"
    if not path.is_file():
        pytest.skip(f"the authors' released weights are not at {path} (a fresh clone has no ../shared)")
    for name in ("gt", "paired", "unpaired"):
        m = load_ppnet(RELEASED / f"ppnet_origin_{name}.pth")
        assert m.input_norm == "none" and m.residual == "none" and m.features == "poses"
        assert set(m.state_dict()) == set(STATE_DICT_KEYS)


def test_released_gt_gives_the_readme_figures(shared_data):
    """The released ground-truth PPnet on every window of real 09 / 10: the README's 0.0094 / 0.0101 m."""
    path = RELEASED / "ppnet_origin_gt.pth"
    if not path.is_file():
        pytest.skip(f"the authors' released weights are not at {path}")
    model = load_ppnet(path)
    segs, _ = load_segments([SetupEntry(GROUND_TRUTH, ["09", "10"])], shared_data / "kitti_odometry")
    test = make_windows(segs, 20, True)
    _, a = evaluate_windows(model, test, 1.0)
    seq = test.sequence_of()
    assert round(float(a["trans_err"][seq == "09"].mean()), 4) == 0.0094
    assert round(float(a["trans_err"][seq == "10"].mean()), 4) == 0.0101
    assert round(float(a["cv_trans_err"][seq == "09"].mean()), 4) == 0.0114
    assert round(float(a["cv_trans_err"][seq == "10"].mean()), 4) == 0.0137


# --------------------------------------------------------------------------------------------------------------
# real data: a short training of the recipe
# --------------------------------------------------------------------------------------------------------------

def test_step_normalised_recipe_beats_constant_velocity_on_real_validation(shared_data):
    """A few epochs of the default recipe on real 00-08 already beat constant velocity on the validation blocks.

    (The full accuracy claim, against the released weights on 09 / 10, is bench/ppnet_real_kitti.py's.)
    """
    segs, _ = load_segments([SetupEntry(GROUND_TRUTH, [f"{i:02d}" for i in range(9)])],
                            shared_data / "kitti_odometry")
    ws = make_windows(segs, 20, True)
    tr, va = split_windows(ws, 10, 250)
    mp = ModelParams(input_norm="step", residual="constant_velocity")
    tp = TrainParams(epochs=3, batch_size=64, lr=1e-3, lr_schedule="cosine", progress=False)
    res = train_ppnet(ws.subset(tr[::3]), ws.subset(va), mp, tp, None, seed=0)
    summary, _ = evaluate_windows(res.model, ws.subset(va), 1.0)
    assert math.isfinite(summary["trans_err_m"])
    assert summary["trans_err_m"] < summary["cv_trans_err_m"]
    # scale-invariant: the same error in metres at the SSM-VO systems' scale
    small, _ = evaluate_windows(res.model, ws.subset(va), 1 / 70)
    assert small["trans_err_m"] == pytest.approx(summary["trans_err_m"], rel=1e-4)


def test_mirror_is_the_reflected_drive():
    """A mirrored window equals the window of the trajectory reflected by M = diag(-1, 1, 1) (T -> M T M)."""
    rng = np.random.default_rng(1)
    rel = np.zeros((40, 6))
    rel[:, 2] = 1.0 + 0.1 * rng.standard_normal(40)
    rel[:, 3:] = 0.03 * rng.standard_normal((40, 3))
    rel[:, :2] = 0.05 * rng.standard_normal((40, 2))
    poses = geo.relative_to_absolute(geo.vec_to_se3(rel))
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    ws = make_windows([Segment("a", "00", poses)], 20, True)
    wm = make_windows([Segment("a", "00", M @ poses @ M)], 20, True)
    which = torch.tensor([True, False] * (len(ws) // 2) + [True] * (len(ws) % 2))
    x, y = mirror_windows(torch.from_numpy(ws.inputs), torch.from_numpy(ws.targets), which)
    w = which.numpy()
    np.testing.assert_allclose(x.numpy()[w], wm.inputs[w], atol=1e-12)
    np.testing.assert_allclose(y.numpy()[w], wm.targets[w], atol=1e-12)
    np.testing.assert_array_equal(x.numpy()[~w], ws.inputs[~w])


# --------------------------------------------------------------------------------------------------------------
# bench/ppnet_real_kitti.py
# --------------------------------------------------------------------------------------------------------------

def _bench():
    import importlib.util

    spec = importlib.util.spec_from_file_location("ppnet_real_kitti", REPO / "bench" / "ppnet_real_kitti.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_skips_without_the_shared_data(tmp_path, capsys):
    assert _bench().main(["--shared", str(tmp_path / "absent")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert "skipped" in out[0] and "skipped" in json.loads(out[-1])


def test_bench_json_on_real_kitti(shared_data, tmp_path, capsys):
    out_file = tmp_path / "b.json"
    assert _bench().main(["--epochs", "1", "--scales", "1", "0.0142857", "--out", str(out_file)]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line == json.loads(out_file.read_text())
    assert line["test_windows"] == {"09": 1571, "10": 1181} and line["recipe"]["epochs"] == 1
    metric, small = line["scales"]["metric"], line["scales"]["1/70"]
    for s in ("09", "10"):
        assert set(metric["ours"][s]) == {"trans_err_m", "rot_err_deg", "pass_0.825", "pass_0.85"}
        # this PPnet is scale-invariant, constant velocity too; the released one is not
        assert small["ours"][s]["trans_err_m"] == pytest.approx(metric["ours"][s]["trans_err_m"], rel=1e-4)
        assert small["constant_velocity"][s]["trans_err_m"] == pytest.approx(
            metric["constant_velocity"][s]["trans_err_m"], rel=1e-9)
        if "released_gt" in metric:
            assert small["released_gt"][s]["trans_err_m"] > 5 * metric["released_gt"][s]["trans_err_m"]


def test_synthetic_bench_trains_each_form_on_the_drives(capsys):
    """bench/ppnet_synthetic.py: the ground-truth setup on the default benchmark's drives, one JSON object."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("ppnet_synthetic", REPO / "bench" / "ppnet_synthetic.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--epochs", "1", "--features", "steps"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["epochs"] == 1 and list(line["forms"]) == ["steps"]
    entry = line["forms"]["steps"]
    assert entry["model"]["features"] == "steps" and entry["train_windows"] > 1000
    for s in ("09", "10"):
        assert entry[s]["windows"] > 800          # the default test sequences are driven to >= 850 m
        assert math.isfinite(entry[s]["trans_err_m"]) and 0 < entry[s]["cv_trans_err_m"] < 0.05
