"""A prediction that covers fewer frames than the ground truth (a truncated SLAM output) is evaluated on the
common frames, as kitti-odom-eval does, and says so: ``n_frames`` of ``n_frames_gt`` in the JSON, a warning on
stderr from ``motionhint evaluate`` and from the evaluate stage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from motionhint import geometry
from motionhint.cli import main as cli_main
from motionhint.evaluation import odometry as ev
from motionhint.trajectory import Trajectory, read_trajectory, write_trajectory

REPO = Path(__file__).resolve().parents[1]


def drive(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = np.zeros((n - 1, 6))
    v[:, 2] = 1.0 + 0.05 * rng.standard_normal(n - 1)
    v[:, 4] = 0.01 * np.sin(np.arange(n - 1) / 15.0)
    return geometry.relative_to_absolute(geometry.vec_to_se3(v))


def noisy(G: np.ndarray, seed: int) -> np.ndarray:
    """An estimate of ``G`` with drift: noise on every relative motion."""
    rng = np.random.default_rng(seed)
    rel = geometry.absolute_to_relative(G)
    n = 0.01 * rng.standard_normal((len(rel), 6))
    return geometry.relative_to_absolute(rel @ geometry.vec_to_se3(n))


def test_truncated_prediction_is_evaluated_on_its_frames():
    G = drive(120, seed=1)
    P = noisy(G, seed=2)
    full = ev.evaluate_odometry(Trajectory(G), Trajectory(P), "7dof", [10, 20], 2)
    assert not full.partial and full.n_frames_gt == 120
    assert full.coverage_note() == "evaluated 120 of 120 ground-truth frames"
    s = full.summary()
    assert s["n_frames"] == s["n_frames_gt"] == 120

    cut = ev.evaluate_odometry(Trajectory(G), Trajectory(P[:80]), "7dof", [10, 20], 2)   # a run that stopped early
    assert cut.partial
    s = cut.summary()
    assert s["n_frames"] == 80 and s["n_frames_gt"] == 120
    note = cut.coverage_note()
    assert note.startswith("evaluated 80 of 120 ground-truth frames (66.7 %") and "frames 0-79" in note
    assert "gaps" not in note
    # the same numbers as evaluating against the ground truth of those frames only (the toolbox's semantics)
    ref = ev.evaluate_odometry(Trajectory(G[:80]), Trajectory(P[:80]), "7dof", [10, 20], 2).summary()
    for k in ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg", "n_segments"):
        assert s[k] == pytest.approx(ref[k], rel=1e-12), k

    keep = np.ones(120, dtype=bool)
    keep[30:40] = False
    gap = ev.evaluate_odometry(Trajectory(G), Trajectory(P[keep], np.flatnonzero(keep)), "7dof", [10, 20], 2)
    assert gap.summary()["n_frames"] == 110 and "frames 0-119 with gaps" in gap.coverage_note()


def test_cli_says_how_many_frames(tmp_path, capsys):
    G = drive(100, seed=3)
    write_trajectory(tmp_path / "gt.txt", Trajectory(G), "kitti")
    write_trajectory(tmp_path / "pred.txt", Trajectory(noisy(G, seed=4)[:60]), "kitti")   # 60 lines of 100
    out = tmp_path / "m.json"
    rc = cli_main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
                   "--json", str(out), "--lengths", "10", "--step-size", "2"])
    assert rc == 0
    cap = capsys.readouterr()
    assert f"warning: {tmp_path / 'pred.txt'}: evaluated 60 of 100 ground-truth frames (60.0 %" in cap.err
    assert "frames evaluated       60 of 100" in cap.out
    data = json.loads(out.read_text())
    assert data["n_frames"] == 60 and data["n_frames_gt"] == 100 and data["n_segments"] > 0

    # a complete prediction: no warning
    write_trajectory(tmp_path / "pred.txt", Trajectory(noisy(G, seed=4)), "kitti")
    assert cli_main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
                     "--json", str(out), "--lengths", "10"]) == 0
    cap = capsys.readouterr()
    assert "warning" not in cap.err and "frames evaluated       100 of 100" in cap.out
    assert json.loads(out.read_text())["n_frames_gt"] == 100


def test_stage_says_how_many_frames(tmp_path, tmp_kitti, monkeypatch, capsys):
    from conftest import tiny_poses

    import stages.evaluate as stage

    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    monkeypatch.chdir(tmp_path)
    root = tmp_kitti(sequences={"09": 40, "10": 32}, size=(8, 24), gt=("09", "10"))
    model = tmp_path / "model"
    for k, (seq, n) in enumerate((("09", 40), ("10", 32))):
        G = read_trajectory(root / "poses" / f"{seq}.txt").poses
        assert np.allclose(G, tiny_poses(n, seed=k))
        P = noisy(G, seed=10 + k)
        write_trajectory(model / "trajectories" / f"{seq}.txt", Trajectory(P[:25] if seq == "10" else P), "kitti")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({
        "dataset": {"root": str(root), "test_sequences": ["09", "10"]},
        "evaluate": {"align": "7dof", "segment_lengths": [2, 5], "step_size": 1}}))
    assert stage.main(["--model-dir", str(model), "--name", "monodepth2-x"]) == 0
    cap = capsys.readouterr()
    assert "warning: monodepth2-x 10:" in cap.err and "evaluated 25 of 32 ground-truth frames" in cap.err
    assert "monodepth2-x 09" not in cap.err
    assert "25 of 32 frames)" in cap.out and "40 of 40 frames)" in cap.out
    data = json.loads((tmp_path / "metrics" / "eval" / "monodepth2-x.json").read_text())
    assert data["sequences"]["10"]["n_frames"] == 25 and data["sequences"]["10"]["n_frames_gt"] == 32
    assert data["sequences"]["09"]["n_frames"] == data["sequences"]["09"]["n_frames_gt"] == 40
