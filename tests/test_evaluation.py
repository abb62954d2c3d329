"""KITTI odometry metrics (kitti-odom-eval semantics), depth metrics, `motionhint evaluate`, stages/evaluate.py."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from motionhint import geometry
from motionhint.cli import main as cli_main
from motionhint.config import from_dict
from motionhint.errors import MotionHintError, ParamsError
from motionhint.evaluation import odometry as ev
from motionhint.evaluation.depth import depth_metrics, resize_depth
from motionhint.evaluation.params import EvaluateParams
from motionhint.trajectory import Trajectory, read_trajectory, write_trajectory

REPO = Path(__file__).resolve().parents[1]

# kitti-odom-eval on KITTI_00_ORB_stereo.txt vs poses/00.txt (../shared/data/README.md)
KNOWN = {
    "7dof": dict(t_err_pct=0.627707845528897, r_err_deg_per_100m=0.25333023483300954, ate_m=0.9377101895571051,
                 rpe_m=0.018952982905791973, rpe_deg=0.058956176346470046),
    "none": dict(t_err_pct=0.6997286638583283, r_err_deg_per_100m=0.2533302348330208, ate_m=7.790293041123625,
                 rpe_m=0.01930131921655865, rpe_deg=0.05895617634622705),
}
EVO_APE_RMSE_00 = 0.937709073611404


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bench():
    return _load(REPO / "bench" / "eval_speed.py", "eval_speed_bench")


@pytest.fixture(scope="module")
def stage():
    import stages.evaluate

    return stages.evaluate


@pytest.fixture(scope="module")
def kitti00(shared_data):
    gt = read_trajectory(shared_data / "kitti_odometry" / "poses" / "00.txt", "kitti")
    pred = read_trajectory(shared_data / "orbslam2" / "KITTI_00_ORB_stereo.txt", "kitti")
    return gt, pred


def drive(n: int, seed: int = 0, step: float = 1.0) -> np.ndarray:
    """A KITTI-like drive: forward steps of about ``step`` m, slow turns, a little height change."""
    rng = np.random.default_rng(seed)
    v = np.zeros((n - 1, 6))
    v[:, 2] = step * (1.0 + 0.1 * rng.standard_normal(n - 1))
    v[:, 1] = 0.01 * rng.standard_normal(n - 1)
    v[:, 4] = 0.03 * np.sin(np.arange(n - 1) / 20.0) + 0.005 * rng.standard_normal(n - 1)
    v[:, 3] = 0.002 * rng.standard_normal(n - 1)
    return geometry.relative_to_absolute(geometry.vec_to_se3(v))


def noisy(G: np.ndarray, seed: int = 1, t_sigma: float = 0.02, r_sigma: float = 0.002) -> np.ndarray:
    """An estimate of ``G`` with drift: noise on every relative motion."""
    rng = np.random.default_rng(seed)
    rel = geometry.absolute_to_relative(G)
    n = np.zeros((len(rel), 6))
    n[:, :3] = t_sigma * rng.standard_normal((len(rel), 3))
    n[:, 3:] = r_sigma * rng.standard_normal((len(rel), 3))
    return geometry.relative_to_absolute(rel @ geometry.vec_to_se3(n))


def similarity(G: np.ndarray, s: float, seed: int = 3) -> np.ndarray:
    """``G`` seen in another world frame and scale: ``P_k = [R R_k | s R t_k + t]``."""
    rng = np.random.default_rng(seed)
    R = geometry.axis_angle_to_matrix(rng.normal(size=3))
    t = rng.normal(size=3) * 10
    P = G.copy()
    P[:, :3, :3] = R @ G[:, :3, :3]
    P[:, :3, 3] = s * G[:, :3, 3] @ R.T + t
    return P


def strict_json(text: str):
    def bad(c):
        raise ValueError(f"invalid JSON constant {c}")
    return json.loads(text, parse_constant=bad)


# --------------------------------------------------------------------------------------------------------------
# known answers and evo
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("align", ["7dof", "none"])
def test_known_answers_kitti00(kitti00, align):
    gt, pred = kitti00
    s = ev.evaluate_odometry(gt, pred, align).summary()
    for key, expected in KNOWN[align].items():
        assert s[key] == pytest.approx(expected, rel=1e-6), key
    assert s["n_segments"] == 3283
    assert s["n_frames"] == 4541
    assert sum(v["n_segments"] for v in s["per_length"].values()) == 3283


def test_evo_ape_agrees_on_kitti00(kitti00):
    """evo's APE after evo's Sim(3) alignment equals ate_m. On the raw files they differ by 1.2e-6
    (relative): the toolbox (and ate_m) first re-bases onto the first pose with a general inverse, and
    KITTI's first ground-truth pose is not exactly orthonormal (R[2,2] = 0.9999999); on the re-based
    poses evo agrees to rounding."""
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    gt, pred = kitti00
    res = ev.evaluate_odometry(gt, pred, "7dof")

    def evo_ape(G, P):
        ref, est = PosePath3D(poses_se3=list(G)), PosePath3D(poses_se3=list(P))
        est.align(ref, correct_scale=True)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        return ape.get_statistic(metrics.StatisticsType.rmse)

    raw = evo_ape(gt.poses, pred.poses)
    assert raw == pytest.approx(EVO_APE_RMSE_00, rel=1e-9)
    assert res.ate_m == pytest.approx(raw, rel=2e-6)
    G = ev.rebase(gt.poses, gt.poses[0])
    P = ev.rebase(pred.poses, pred.poses[0])
    assert res.ate_m == pytest.approx(evo_ape(G, P), rel=1e-9)


def test_evo_ape_agrees_on_synthetic():
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    G = drive(300, seed=4)
    P = similarity(noisy(G, seed=5), 0.4)
    ref, est = PosePath3D(poses_se3=list(G)), PosePath3D(poses_se3=list(P))
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    res = ev.evaluate_odometry(G, P, "7dof", [10, 50], 5)
    assert res.ate_m == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    assert res.ate_m > 0.05


# --------------------------------------------------------------------------------------------------------------
# the vectorised search against the loop
# --------------------------------------------------------------------------------------------------------------

def test_loop_and_vectorised_agree(bench):
    G = drive(700, seed=7)
    P = noisy(G, seed=8)
    rng = np.random.default_rng(9)
    valid = rng.random(len(G)) > 0.15
    lengths = (5.0, 10.0, 25.0, 60.0, 200.0, 5000.0)       # the last one longer than the trajectory
    for step, mask in ((1, None), (3, valid), (10, valid)):
        loop = bench.segment_errors_loop(G, P, mask, lengths, step)
        vec = ev.segment_errors(G, P, mask, lengths, step)
        assert len(vec) > 100
        assert vec.first.tolist() == loop["first"]
        assert vec.last.tolist() == loop["last"]
        assert vec.length.tolist() == loop["length"]
        np.testing.assert_allclose(vec.t_err, loop["t_err"], rtol=1e-9, atol=0)
        np.testing.assert_allclose(vec.r_err, loop["r_err"], rtol=1e-7, atol=1e-15)
        assert 5000.0 not in vec.length
        if mask is not None:
            assert mask[vec.first].all() and mask[vec.last].all()


def test_segment_end_is_strictly_beyond_the_length():
    # positions exactly 1 m apart: a 3 m segment from frame 0 ends at frame 4 (dist 4 > 3), not 3 (dist 3)
    G = np.tile(np.eye(4), (10, 1, 1))
    G[:, 2, 3] = np.arange(10.0)
    seg = ev.segment_errors(G, G, None, [3.0], 1)
    assert seg.first.tolist() == [0, 1, 2, 3, 4, 5]
    assert seg.last.tolist() == [4, 5, 6, 7, 8, 9]
    assert np.all(seg.t_err == 0) and np.all(seg.r_err == 0)


def test_inv_affine_matches_linalg_inv():
    rng = np.random.default_rng(0)
    T = geometry.vec_to_se3(rng.normal(size=(50, 6)))
    T[:, :3, :3] *= 1 + 1e-7 * rng.normal(size=(50, 3, 3))     # not exactly orthonormal, like KITTI files
    np.testing.assert_allclose(ev.inv_affine(T), np.linalg.inv(T), rtol=0, atol=1e-13)


# --------------------------------------------------------------------------------------------------------------
# frames, re-basing, alignment
# --------------------------------------------------------------------------------------------------------------

def test_missing_frames_in_13_number_file(tmp_path, bench):
    G = drive(260, seed=11)
    P = noisy(G, seed=12)
    keep = np.ones(len(G), dtype=bool)
    keep[:7] = False                       # the prediction starts late
    keep[50:64] = False                    # a gap
    keep[200] = False
    frames = np.flatnonzero(keep)
    write_trajectory(tmp_path / "gt.txt", Trajectory(G), "kitti")
    write_trajectory(tmp_path / "pred.txt", Trajectory(P[keep], frames), "kitti-indexed")
    assert len((tmp_path / "pred.txt").read_text().splitlines()[0].split()) == 13
    gt, pred = read_trajectory(tmp_path / "gt.txt"), read_trajectory(tmp_path / "pred.txt")
    lengths = (10.0, 20.0, 40.0)

    res = ev.evaluate_odometry(gt, pred, "none", lengths, 5)
    assert res.frames.tolist() == frames.tolist()
    # both re-based onto the first predicted frame (7)
    np.testing.assert_allclose(res.pred[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(res.gt[0], np.eye(4), atol=1e-12)
    # segments: only those whose start and end frames are predicted, same numbers as the loop
    G0 = ev.rebase(G, G[7])
    P0 = np.zeros_like(G0)
    P0[keep] = ev.rebase(P[keep], P[7])
    loop = bench.segment_errors_loop(G0, P0, keep, lengths, 5)
    assert res.segments.first.tolist() == loop["first"] and res.segments.last.tolist() == loop["last"]
    np.testing.assert_allclose(res.segments.t_err, loop["t_err"], rtol=1e-9)
    assert not np.isin(res.segments.first, np.flatnonzero(~keep)).any()
    # ATE over the predicted frames only; RPE over consecutive predicted pairs only
    err = np.linalg.norm(G0[keep, :3, 3] - P0[keep, :3, 3], axis=1)
    assert res.ate_m == pytest.approx(math.sqrt(np.mean(err ** 2)), rel=1e-12)
    pairs = int(np.sum(keep[:-1] & keep[1:]))
    assert res.n_rpe_pairs == pairs
    s = res.summary()
    assert s["n_frames"] == int(keep.sum())


def test_prediction_frames_beyond_ground_truth_are_ignored():
    G = drive(120, seed=2)
    P = noisy(drive(150, seed=2), seed=3)[:150]
    a = ev.evaluate_odometry(Trajectory(G), Trajectory(P[:120]), "7dof", [10, 20], 2).summary()
    b = ev.evaluate_odometry(Trajectory(G), Trajectory(P), "7dof", [10, 20], 2).summary()
    assert a == b


def test_no_common_frames_is_an_error():
    G = drive(20)
    with pytest.raises(MotionHintError, match="no frame in common"):
        ev.evaluate_odometry(Trajectory(G), Trajectory(G, np.arange(100, 120)), "none")


def test_alignment_modes_on_a_similarity_transformed_trajectory():
    G = drive(400, seed=21)
    P = similarity(G, 2.5)
    r = {a: ev.evaluate_odometry(G, P, a, [20, 50, 100], 5) for a in ev.ALIGN_MODES}
    # 7dof undoes any similarity; after re-basing onto the first frame only the scale is left, so the
    # least-squares scale undoes it as well
    for a in ("7dof", "scale"):
        s = r[a].summary()
        assert s["ate_m"] < 1e-9, a
        assert s["t_err_pct"] < 1e-9 and s["r_err_deg_per_100m"] < 1e-5, a
        assert r[a].scale == pytest.approx(1 / 2.5, rel=1e-9)
    for a in ("6dof", "none"):
        s = r[a].summary()
        assert s["ate_m"] > 10, a
        assert s["t_err_pct"] > 50, a            # the scale is wrong by 2.5x
        assert s["r_err_deg_per_100m"] < 1e-5, a  # rotations are exact whatever the alignment
        assert r[a].scale == 1.0
    np.testing.assert_allclose(r["7dof"].pred[:, :3, 3], r["7dof"].gt[:, :3, 3], atol=1e-8)

    # with noise: each alignment family contains the previous one, so the ATE can only shrink
    Q = similarity(noisy(G, seed=22), 0.7)
    ate = {a: ev.evaluate_odometry(G, Q, a, [50], 10).ate_m for a in ev.ALIGN_MODES}
    assert ate["7dof"] <= ate["6dof"] <= ate["none"]
    assert ate["7dof"] <= ate["scale"] <= ate["none"]


def test_rpe_pairs_and_units():
    G = np.tile(np.eye(4), (5, 1, 1))
    G[:, 2, 3] = np.arange(5.0)
    P = G.copy()
    P[:, 2, 3] = np.arange(5.0) * 1.1                          # 0.1 m too far every frame
    m, d, n = ev.rpe(G, P)
    assert n == 4
    assert m == pytest.approx(0.1, rel=1e-12) and d == 0.0
    R = np.tile(np.eye(4), (5, 1, 1))
    R[:, :3, :3] = geometry.axis_angle_to_matrix(np.outer(np.arange(5.0), [0, np.radians(1.0), 0]))
    m, d, n = ev.rpe(np.tile(np.eye(4), (5, 1, 1)), R)        # turning 1 degree a frame, standing still
    assert m == 0.0 and d == pytest.approx(1.0, rel=1e-9)
    m, d, n = ev.rpe(G[[0, 1, 3, 4]], P[[0, 1, 3, 4]], np.array([0, 1, 3, 4]))
    assert n == 2
    assert ev.rpe(G[[0, 2]], P[[0, 2]], np.array([0, 2]))[2] == 0


# --------------------------------------------------------------------------------------------------------------
# summaries, JSON, pooling
# --------------------------------------------------------------------------------------------------------------

def test_too_short_trajectory_gives_null_not_nan():
    G = drive(30, seed=1)                     # about 29 m
    res = ev.evaluate_odometry(G, noisy(G), "7dof")
    s = res.summary()
    assert s["n_segments"] == 0
    assert s["t_err_pct"] is None and s["r_err_deg_per_100m"] is None
    assert all(v == {"t_err_pct": None, "r_err_deg_per_100m": None, "n_segments": 0}
               for v in s["per_length"].values())
    assert list(s["per_length"]) == ["100", "200", "300", "400", "500", "600", "700", "800"]
    assert s["ate_m"] > 0 and s["rpe_m"] > 0
    strict_json(json.dumps(s, allow_nan=False))


def test_single_frame_has_no_rpe():
    G = drive(3)
    s = ev.evaluate_odometry(G[:1], G[:1], "none").summary()
    assert s["rpe_m"] is None and s["rpe_deg"] is None and s["ate_m"] == 0.0
    json.dumps(s, allow_nan=False)


def test_pooled_average_weights_segments():
    a, b = drive(300, seed=31), drive(150, seed=32)
    pa, pb = noisy(a, seed=33, t_sigma=0.05), noisy(b, seed=34, t_sigma=0.01)
    lengths = [10, 30, 60]
    ra = ev.evaluate_odometry(a, pa, "7dof", lengths, 3)
    rb = ev.evaluate_odometry(b, pb, "7dof", lengths, 3)
    pooled = ev.evaluate_pooled([(a, pa), (b, pb)], "7dof", lengths, 3)
    na, nb = len(ra.segments), len(rb.segments)
    assert pooled["n_segments"] == na + nb and pooled["n_sequences"] == 2
    sa, sb = ra.summary(), rb.summary()
    assert pooled["t_err_pct"] == pytest.approx((sa["t_err_pct"] * na + sb["t_err_pct"] * nb) / (na + nb),
                                                rel=1e-12)
    assert pooled["t_err_pct"] != pytest.approx((sa["t_err_pct"] + sb["t_err_pct"]) / 2, rel=1e-3)
    mean = ev.mean_of_sequences([sa, sb])
    assert mean["ate_m"] == pytest.approx((sa["ate_m"] + sb["ate_m"]) / 2)


def test_per_length_keys_and_values():
    G = drive(400, seed=41)
    s = ev.evaluate_odometry(G, noisy(G), "7dof", [12.5, 50, 100], 4).summary()
    assert list(s["per_length"]) == ["12.5", "50", "100"]
    res = ev.evaluate_odometry(G, noisy(G), "7dof", [12.5, 50, 100], 4)
    m = res.segments.length == 50.0
    assert s["per_length"]["50"]["t_err_pct"] == pytest.approx(np.mean(res.segments.t_err[m]) * 100)
    assert s["per_length"]["50"]["r_err_deg_per_100m"] == pytest.approx(
        np.degrees(np.mean(res.segments.r_err[m])) * 100)


def test_params_section():
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    cfg = from_dict(EvaluateParams, params["evaluate"], "evaluate")
    assert cfg.align in ev.ALIGN_MODES and cfg.step_size >= 1
    smoke = yaml.safe_load((REPO / "profiles" / "smoke" / "evaluate.yaml").read_text())
    from_dict(EvaluateParams, {**params["evaluate"], **smoke["evaluate"]}, "evaluate")
    with pytest.raises(ParamsError, match="evaluate.align"):
        from_dict(EvaluateParams, {"align": "sim3"}, "evaluate")
    with pytest.raises(ParamsError, match="segment_lengths"):
        from_dict(EvaluateParams, {"segment_lengths": [100, -5]}, "evaluate")
    with pytest.raises(ParamsError, match="max_depth"):
        from_dict(EvaluateParams, {"depth": {"min_depth": 1.0, "max_depth": 0.5}}, "evaluate")
    with pytest.raises(ParamsError, match="unknown key"):
        from_dict(EvaluateParams, {"lengths": [1]}, "evaluate")


# --------------------------------------------------------------------------------------------------------------
# depth
# --------------------------------------------------------------------------------------------------------------

def test_depth_metrics_by_hand():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])          # 0 = no depth
    pred = np.array([[1.0, 2.0], [2.0, 5.0]])
    m = depth_metrics(pred, gt, median_scaling=False)
    assert m["abs_rel"] == pytest.approx((2 / 4) / 3)
    assert m["sq_rel"] == pytest.approx((4 / 4) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt(4 / 3))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(2) ** 2 / 3))
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((2 / 3, 2 / 3, 2 / 3))
    assert m["n_images"] == 1 and "scale_ratio_median" not in m
    # medians are 2 and 2: median scaling changes nothing here
    m2 = depth_metrics(pred, gt, median_scaling=True)
    assert m2["abs_rel"] == pytest.approx(m["abs_rel"]) and m2["scale_ratio_median"] == pytest.approx(1.0)


def test_depth_median_scaling_clamping_and_averaging():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 60, size=(3, 6, 7))
    gt[0, 0, 0] = 0.0
    gt[1, 1, 1] = 85.0                                   # beyond max_depth: ignored
    m = depth_metrics(gt * 3.0, gt)
    assert m["abs_rel"] == pytest.approx(0, abs=1e-12) and m["a1"] == 1.0
    assert m["scale_ratio_median"] == pytest.approx(1 / 3) and m["scale_ratio_std"] == pytest.approx(0, abs=1e-12)
    # clamping to max_depth after scaling
    pred = np.full((1, 2, 2), 10.0)
    pred[0, 0, 0] = 1000.0
    g = np.array([[[10.0, 10.0], [10.0, 10.0]]])
    c = depth_metrics(pred, g, max_depth=80.0)
    assert c["rmse"] == pytest.approx(math.sqrt((80 - 10) ** 2 / 4))
    # the mean over images, not over pixels; an image without valid depth is skipped
    g2 = np.stack([np.full((2, 2), 10.0), np.full((2, 2), 10.0), np.zeros((2, 2))])
    p2 = np.stack([np.full((2, 2), 10.0), np.array([[10.0, 10.0], [10.0, 20.0]]), np.ones((2, 2))])
    r = depth_metrics(p2, g2, median_scaling=False)
    assert r["n_images"] == 2
    assert r["abs_rel"] == pytest.approx((0 + 0.25) / 2)
    with pytest.raises(MotionHintError, match="no image has valid"):
        depth_metrics(np.ones((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError):
        depth_metrics(np.ones((2, 2)), np.ones((2, 3)))


def test_resize_depth():
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    up = resize_depth(d[None], (6, 8))
    assert up.shape == (1, 6, 8) and up.dtype == np.float32
    assert d.min() <= up.min() and up.max() <= d.max()
    assert np.array_equal(resize_depth(d, (3, 4)), d)


# --------------------------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------------------------

def test_cli_evaluate(tmp_path, capsys):
    G = drive(200, seed=51)
    P = similarity(noisy(G, seed=52), 0.5)
    keep = np.ones(len(G), dtype=bool)
    keep[100:110] = False
    write_trajectory(tmp_path / "gt.txt", Trajectory(G), "kitti")
    write_trajectory(tmp_path / "pred.txt", Trajectory(P[keep], np.flatnonzero(keep)), "kitti-indexed")
    out = tmp_path / "out" / "m.json"
    rc = cli_main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
                   "--align", "7dof", "--json", str(out), "--lengths", "10", "50", "--step-size", "2"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "t_err (%)" in text and "ATE (m)" in text
    data = strict_json(out.read_text())
    for key in ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg", "per_length", "n_segments",
                "n_frames", "align"):
        assert key in data
    assert data["n_frames"] == int(keep.sum()) and data["align"] == "7dof"
    assert list(data["per_length"]) == ["10", "50"]
    direct = ev.evaluate_odometry(read_trajectory(tmp_path / "gt.txt"), read_trajectory(tmp_path / "pred.txt"),
                                  "7dof", [10, 50], 2).summary()
    assert data["t_err_pct"] == direct["t_err_pct"] and data["ate_m"] == direct["ate_m"]
    assert not list(out.parent.glob("*.tmp"))

    # too short for the default lengths: valid JSON with nulls
    rc = cli_main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
                   "--json", str(out), "--lengths", "5000"])
    assert rc == 0
    data = strict_json(out.read_text())
    assert data["n_segments"] == 0 and data["t_err_pct"] is None
    assert "shorter than every segment length" in capsys.readouterr().out


def test_cli_bad_files(tmp_path, capsys):
    write_trajectory(tmp_path / "gt.txt", Trajectory(drive(20)), "kitti")
    bad = tmp_path / "bad.txt"
    lines = (tmp_path / "gt.txt").read_text().splitlines()
    lines[3] = " ".join(lines[3].split()[:11])
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "m.json"
    rc = cli_main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(bad), "--json", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"{bad}:4" in err and "expected 12 numbers, got 11" in err
    assert not out.exists()
    rc = cli_main(["evaluate", "--gt", str(tmp_path / "missing.txt"), "--pred", str(bad)])
    assert rc == 2 and "missing.txt: file not found" in capsys.readouterr().err
    rc = cli_main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "gt.txt"),
                   "--step-size", "0"])
    assert rc == 2 and "--step-size" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------------------------------

def _stage_setup(tmp_path, tmp_kitti, depth_for=("09",)):
    from conftest import tiny_poses

    root = tmp_kitti(sequences={"09": 40, "10": 32}, size=(8, 24), gt=("09", "10"), depth=True)
    model = tmp_path / "model"
    for k, (seq, n) in enumerate((("09", 40), ("10", 32))):
        G = tiny_poses(n, seed=k)
        write_trajectory(model / "trajectories" / f"{seq}.txt", Trajectory(similarity(noisy(G, seed=60 + k), 0.3)),
                         "kitti")
    from motionhint.kitti import KittiOdometry

    ds = KittiOdometry(root)
    for seq in depth_for:
        frames = np.arange(0, 40, 3)
        gt_d = np.stack([ds.sequence(seq).load_depth(f) for f in frames])
        pred = np.stack([resize_depth(2.0 * np.where(g > 0, g, 1.0), (4, 12)) for g in gt_d]).astype(np.float16)
        (model / "depth").mkdir(parents=True, exist_ok=True)
        np.savez(model / "depth" / f"{seq}.npz", depth=pred, frames=frames)
    params = {
        "dataset": {"root": str(root), "train_sequences": ["00"], "test_sequences": ["09", "10"]},
        "evaluate": {"align": "7dof", "segment_lengths": [2, 5, 10, 1000], "step_size": 1},
        "ablations": {"tiny": {"system": "monodepth2"}},
    }
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    return root, model


def test_stage_evaluate(tmp_path, tmp_kitti, stage, monkeypatch, capsys):
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    monkeypatch.chdir(tmp_path)
    root, model = _stage_setup(tmp_path, tmp_kitti)
    assert stage.main(["--model-dir", str(model), "--name", "tiny"]) == 0
    assert "wrote metrics/eval/tiny.json" in capsys.readouterr().out

    data = strict_json((tmp_path / "metrics" / "eval" / "tiny.json").read_text())
    assert set(data["sequences"]) == {"09", "10"} and data["align"] == "7dof"
    direct = ev.evaluate_odometry(read_trajectory(root / "poses" / "09.txt"),
                                  read_trajectory(model / "trajectories" / "09.txt"), "7dof", [2, 5, 10, 1000], 1)
    s09 = data["sequences"]["09"]
    assert s09["t_err_pct"] == direct.summary()["t_err_pct"] and s09["ate_m"] == direct.ate_m
    assert s09["n_segments"] > 50 and s09["n_frames"] == 40
    assert s09["depth"]["n_images"] == 14
    assert s09["depth"]["abs_rel"] < 0.05 and s09["depth"]["a1"] > 0.95
    assert s09["depth"]["scale_ratio_median"] == pytest.approx(0.5, rel=0.05)
    assert "depth" not in data["sequences"]["10"] and "depth" not in data["mean"]
    assert data["mean"]["ate_m"] == pytest.approx((s09["ate_m"] + data["sequences"]["10"]["ate_m"]) / 2)
    assert data["pooled"]["n_segments"] == s09["n_segments"] + data["sequences"]["10"]["n_segments"]

    plots = tmp_path / "plots" / "eval" / "tiny"
    assert sorted(p.name for p in plots.iterdir()) == [
        "segment_errors.csv", "trajectory_09.csv", "trajectory_09.png", "trajectory_10.csv", "trajectory_10.png"]
    traj = (plots / "trajectory_09.csv").read_text().splitlines()
    assert traj[0] == "source,frame,x,z" and len(traj) == 1 + 2 * 40
    assert traj[1].startswith("gt,0,") and traj[41].startswith("pred,0,")
    x, z = (float(v) for v in traj[-1].split(",")[2:])
    assert x == pytest.approx(direct.pred[-1, 0, 3], abs=1e-6) and z == pytest.approx(direct.pred[-1, 2, 3], abs=1e-6)
    seg = (plots / "segment_errors.csv").read_text().splitlines()
    assert seg[0] == "length,t_err_pct,r_err_deg_per_100m,n_segments,sequence"
    assert {r.split(",")[-1] for r in seg[1:]} == {"09", "10"}
    assert not any(r.startswith("1000") for r in seg[1:])          # no segment of 1000 m: no row
    assert (plots / "trajectory_09.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stage_errors_leave_no_output(tmp_path, tmp_kitti, stage, monkeypatch, capsys):
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    monkeypatch.chdir(tmp_path)
    root, model = _stage_setup(tmp_path, tmp_kitti, depth_for=())
    (model / "trajectories" / "10.txt").unlink()
    assert stage.main(["--model-dir", str(model), "--name", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "10.txt: predicted trajectory not found" in err
    assert not (tmp_path / "metrics").exists() and not (tmp_path / "plots").exists()

    write_trajectory(model / "trajectories" / "10.txt", Trajectory(drive(32)), "kitti")
    np.savez(model / "depth.npz", x=np.zeros(1))
    (model / "depth").mkdir()
    np.savez(model / "depth" / "10.npz", depth=np.ones((2, 4, 12), np.float16), frames=np.array([0, 99]))
    assert stage.main(["--model-dir", str(model), "--name", "tiny"]) == 2
    assert "10.npz: frame 99 is outside the sequence" in capsys.readouterr().err
    assert not (tmp_path / "metrics").exists()


def test_dvc_plots_cover_every_evaluation():
    """dvc.yaml's top-level plots name every evaluate / evaluate_pretrain output and test sequence."""
    dvc = yaml.safe_load((REPO / "dvc.yaml").read_text())
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    seqs = params["dataset"]["test_sequences"]
    names = [f"pretrain-{s}" for s in dvc["stages"]["evaluate_pretrain"]["foreach"]] + list(params["ablations"])
    plots = {k: v for entry in dvc["plots"] for k, v in entry.items()}
    for name in names:
        t = plots[f"eval/{name}/trajectories"]
        files = [f"plots/eval/{name}/trajectory_{s}.csv" for s in seqs]
        assert t["x"] == {f: "x" for f in files} and t["y"] == {f: "z" for f in files}
        e = plots[f"eval/{name}/segment_errors"]
        assert e["x"] == "length"
        assert e["y"] == {f"plots/eval/{name}/segment_errors.csv": ["t_err_pct", "r_err_deg_per_100m"]}
        for p in (t, e):
            template = json.loads((REPO / p["template"]).read_text())
            assert template["data"] == {"values": "<DVC_METRIC_DATA>"}
    assert len(plots) == 2 * len(names)


@pytest.mark.slow
def test_stage_evaluate_logs_to_mlflow(tmp_path, tmp_kitti, monkeypatch):
    """The stage's metrics and outputs reach a real MLflow store (SQLite), tagged with the ablation."""
    import os
    import subprocess
    import sys

    from motionhint.tracking.runs import stage_runs

    root, model = _stage_setup(tmp_path, tmp_kitti)
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    env = {k: v for k, v in os.environ.items() if k not in ("DVC_ROOT", "MOTIONHINT_TRACKING")}
    env.update({"MLFLOW_TRACKING_URI": "", "DVC_STAGE": "evaluate@tiny", "DVC_EXP_NAME": "eval-test"})
    r = subprocess.run([sys.executable, str(REPO / "stages" / "evaluate.py"), "--model-dir", str(model),
                        "--name", "tiny"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    runs = [x for x in stage_runs(f"sqlite:///{tmp_path / 'mlflow.db'}")
            if x["tags"].get("motionhint.kind") == "stage"]
    assert len(runs) == 1
    run = runs[0]
    assert run["name"] == "evaluate@tiny" and run["status"] == "FINISHED"
    assert run["tags"]["motionhint.ablation"] == "tiny" and run["tags"]["motionhint.system"] == "monodepth2"
    data = json.loads((tmp_path / "metrics" / "eval" / "tiny.json").read_text())
    assert run["metrics"]["09/t_err_pct"] == pytest.approx(data["sequences"]["09"]["t_err_pct"])
    assert run["metrics"]["09/depth/abs_rel"] == pytest.approx(data["sequences"]["09"]["depth"]["abs_rel"])
    assert run["metrics"]["mean/ate_m"] == pytest.approx(data["mean"]["ate_m"])
    assert "09/per_length/5/t_err_pct" in run["metrics"]
    assert run["params"]["align"] == "7dof"
    assert run["tags"]["motionhint.dataset.path"] == str(root)          # the dataset it evaluated on
    assert run["tags"]["motionhint.dataset.dvc_md5"].endswith(".dir")
    artifacts = tmp_path / "mlartifacts"
    assert any(p.name == "tiny.json" for p in artifacts.rglob("*.json"))
    assert any(p.name == "trajectory_09.png" for p in artifacts.rglob("*.png"))
