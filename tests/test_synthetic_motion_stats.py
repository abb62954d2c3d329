"""The synthetic benchmark moves like KITTI: motion statistics of its drives against the real ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from motionhint import geometry
from motionhint.synthetic.benchmark import KITTI_SEQUENCES, RATE_HZ, plan_sequence, sequence_plans
from motionhint.synthetic.motion import kitti_poses
from motionhint.synthetic.motion_stats import STAT_KEYS, motion_statistics
from motionhint.synthetic.params import synthesize_params

ROOT = Path(__file__).resolve().parents[1]


# --- the statistics themselves ------------------------------------------------------------------------------------

def _drive(steps: list[float], yaw_deg: list[float]) -> np.ndarray:
    """Poses of a planar drive (camera axes: x right, y down, z forward) from per-frame steps and yaw changes."""
    T = np.eye(4)
    out = [T.copy()]
    for s, y in zip(steps, yaw_deg):
        M = geometry.make_se3(geometry.axis_angle_to_matrix([0.0, np.radians(y), 0.0]), [0.0, 0.0, s])
        T = T @ M
        out.append(T.copy())
    return np.stack(out)


def test_constant_motion_has_no_residual_and_known_steps():
    st = motion_statistics([_drive([1.2] * 30, [0.5] * 30)])
    assert st["cv_t_p90"] < 1e-12 and st["cv_r_p90"] < 1e-9 and st["dstep_p90"] < 1e-12
    assert st["step_p50"] == pytest.approx(1.2) and st["step_p99"] == pytest.approx(1.2)
    assert st["stopped_share"] == 0.0 and st["pairs"] == 30 and st["triples"] == 29


def test_residuals_steps_and_stops_follow_their_definitions():
    # steps 1.0, 1.0, 1.1, 1.1, ... : the step changes by 0.1 m every second frame; yaw changes by 0.3 deg on
    # the same frames; two of the 40 steps are standstills
    steps = [1.0 + 0.1 * (k // 2 % 2) for k in range(38)] + [0.0, 0.02]
    yaws = [0.3 * (k // 2 % 2) for k in range(38)] + [0.0, 0.0]
    G = _drive(steps, yaws)
    st = motion_statistics([G, G])
    assert st["pairs"] == 80 and st["triples"] == 78
    assert st["stopped_share"] == pytest.approx(4 / 80)
    assert st["step_p50"] == pytest.approx(1.05, abs=0.051)
    # half of the step changes are 0.1 m (and the two at the stop are ~1 m): the p90 is 0.1 m
    assert st["dstep_p90"] == pytest.approx(0.1, abs=1e-9)
    assert st["cv_r_p90"] == pytest.approx(0.3, abs=1e-6)
    # the translation residual of a step change of 0.1 m with a rotation change of 0.3 deg
    assert 0.1 <= st["cv_t_p90"] <= 0.1 + 1.1 * np.radians(0.3) + 1e-9


def test_bad_sequences_raise():
    with pytest.raises(ValueError, match="sequence 1: needs at least 3 poses"):
        motion_statistics([_drive([1.0] * 5, [0.0] * 5), np.stack([np.eye(4)] * 2)])
    with pytest.raises(ValueError, match=r"sequence 0: expected poses of shape \[N, 4, 4\]"):
        motion_statistics([np.zeros((5, 3, 4))])
    with pytest.raises(ValueError, match="no pose sequences"):
        motion_statistics([])


# --- the default benchmark against real KITTI ---------------------------------------------------------------------

def _default_params():
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    return synthesize_params(params["synthesize"]), int(params.get("seed", 0))


@pytest.fixture(scope="module")
def default_drives():
    """The ground truth of all 22 sequences of the default benchmark, from its drives (no rendering)."""
    p, seed = _default_params()
    out = {}
    for plan in sequence_plans(p):
        _, drive, _ = plan_sequence(plan, p, seed)
        out[plan.name] = (drive, kitti_poses(drive.cam_to_map))
    return out


def test_default_benchmark_moves_like_kitti(default_drives, shared_data):
    from motionhint.trajectory import read_trajectory

    poses = shared_data / "kitti_odometry" / "poses"
    files = [poses / f"{i:02d}.txt" for i in range(11)]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        pytest.skip(f"real KITTI poses {', '.join(missing)} not found in {poses}")
    kitti = motion_statistics([read_trajectory(f, "kitti").poses for f in files])
    # both at 10 Hz: the per-frame figures compare directly
    for drive, _ in default_drives.values():
        np.testing.assert_allclose(np.diff(drive.times), 1.0 / RATE_HZ)
    synth = motion_statistics([G for _, G in default_drives.values()])
    off = []
    for k in STAT_KEYS:
        lo, hi = (0.5, 2.0) if k == "stopped_share" else (0.7, 1.3)
        ratio = synth[k] / kitti[k]
        if not lo <= ratio <= hi:
            off.append(f"{k}: synthetic {synth[k]:.4g}, KITTI {kitti[k]:.4g} (ratio {ratio:.2f}, allowed {lo}-{hi})")
    assert not off, "\n".join(off)


def test_default_drives_turn_stop_and_change_speed(default_drives):
    names = {n: c for n, _, c in KITTI_SEQUENCES}
    turns = stops = 0
    for name, (drive, _) in default_drives.items():
        h = np.degrees(np.unwrap(drive.heading))
        yaw = np.convolve(np.degrees(drive.yaw_rate), np.ones(10) / 10, mode="same")
        on = np.abs(yaw) > 1.0
        edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
        n_turns = sum(1 for a, b in zip(edges[::2], edges[1::2]) if abs(h[min(b, len(h) - 1)] - h[a]) > 15.0)
        turns += n_turns
        stops += int(np.any(drive.speed[5:] < 0.05))
        if names[name] in ("urban", "residential") and drive.path_length > 200.0:
            assert n_turns >= 1, (name, n_turns)
        # speed changes: no drive cruises at one speed
        moving = drive.speed > 1.0
        assert np.std(drive.speed[moving]) > 0.5, name
    assert turns >= 30 and stops >= 3, (turns, stops)


def test_test_sequences_are_long_enough_for_every_kitti_segment_length(default_drives):
    from motionhint.evaluation.odometry import segment_errors

    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    lengths = params["evaluate"]["segment_lengths"]
    step = params["evaluate"]["step_size"]
    assert max(lengths) == 800
    for name in ("09", "10"):
        _, G = default_drives[name]
        seg = segment_errors(G, G, lengths=lengths, step_size=step)
        for length in lengths:
            # several start frames for every length, 800 m included
            assert np.sum(seg.length == length) >= 3, (name, length, int(np.sum(seg.length == length)))
