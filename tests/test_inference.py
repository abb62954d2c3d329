"""Inference (trajectories, depth, step scale) and the pretrain stage end to end on a tiny dataset."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from motionhint import geometry
from motionhint.kitti import KittiOdometry
from motionhint.runtime import seed_everything
from motionhint.ssmvo import inference
from motionhint.ssmvo.data import load_image_resized
from motionhint.ssmvo.systems import SystemConfig, build_system
from motionhint.trajectory import Trajectory, read_trajectory

REPO = Path(__file__).resolve().parents[1]
S = 64


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def system():
    seed_everything(0)
    s = build_system("monodepth2", SystemConfig(height=S, width=S))
    # a trained network predicts motions of some size; a fresh one nearly zero: scale the pose head up
    with torch.no_grad():
        s.pose.net[3].weight.mul_(50.0)
        s.pose.net[3].bias.normal_(0.0, 0.5)
    return s


def _frames(seq, frames):
    imgs = np.stack([load_image_resized(seq.image_path(f), S, S) for f in frames])
    return torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255.0


def test_trajectory_chains_pair_predictions(tmp_kitti, system):
    root = tmp_kitti(sequences={"09": 7}, size=(S, 2 * S))
    seq = KittiOdometry(root).sequence("09")
    system.train()
    traj = inference.predict_trajectory(system, seq, S, S, batch_size=4, device="cpu")
    assert system.training                                     # the mode is restored
    assert len(traj) == 7 and list(traj.frames) == list(range(7))
    np.testing.assert_allclose(traj.stamps, 0.1 * np.arange(7))
    np.testing.assert_array_equal(traj.poses[0], np.eye(4))
    # the same motions one pair at a time, in eval mode
    system.eval()
    with torch.no_grad():
        rel = np.concatenate([system.predict_relative(_frames(seq, [i]), _frames(seq, [i + 1])).double().numpy()
                              for i in range(6)])
    system.train()
    assert np.linalg.norm(rel[:, :3], axis=1).min() > 1e-4   # not a trivial identity trajectory
    expect = geometry.relative_to_absolute(geometry.vec_to_se3(rel))
    np.testing.assert_allclose(traj.poses, expect, atol=1e-5)
    for bs in (1, 3, 16):
        other = inference.predict_trajectory(system, seq, S, S, batch_size=bs, device="cpu")
        np.testing.assert_allclose(other.poses, traj.poses, atol=1e-5)
    # strided pairs are the same motions
    sub = inference.predict_relative_pairs(system, seq, [5, 0, 2, 0], S, S, batch_size=2, device="cpu")
    np.testing.assert_allclose(sub, rel[[5, 0, 2, 0]], atol=1e-5)
    with pytest.raises(ValueError, match="pair starts"):
        inference.predict_relative_pairs(system, seq, [6], S, S)


def test_depth_sequence(tmp_kitti, system):
    root = tmp_kitti(sequences={"10": 5}, size=(S, 2 * S), depth=True)
    seq = KittiOdometry(root).sequence("10")
    depth = inference.predict_depth_sequence(system, seq, S, S, batch_size=2, device="cpu")
    assert depth.shape == (5, S, S) and depth.dtype == np.float16
    system.eval()
    with torch.no_grad():
        ref = system.predict_depth(_frames(seq, [3]))[0, 0].numpy()
    system.train()
    np.testing.assert_allclose(depth[3].astype(np.float32), ref, rtol=2e-3)
    some = inference.predict_depth_sequence(system, seq, S, S, frames=[4, 1], device="cpu")
    np.testing.assert_allclose(some.astype(np.float32), depth[[4, 1]].astype(np.float32), rtol=2e-3)
    # depth metrics: the ground truth itself (at the prediction's size) scores perfectly
    gt = np.stack([seq.load_depth(i) for i in range(5)])
    import cv2
    small = np.stack([cv2.resize(g, (S, S), interpolation=cv2.INTER_NEAREST) for g in gt])
    perfect = inference.sequence_depth_metrics(small * 3.0, seq)     # median scaling removes the factor 3
    assert perfect["abs_rel"] < 0.05 and perfect["a1"] > 0.95 and perfect["n_images"] == 5
    m = inference.sequence_depth_metrics(depth, seq)
    assert m["abs_rel"] > perfect["abs_rel"]
    root2 = tmp_kitti(sequences={"11": 3}, size=(S, 2 * S), root=root.parent / "nodepth")
    assert inference.sequence_depth_metrics(depth[:3], KittiOdometry(root2).sequence("11")) is None


def test_median_step():
    v = np.zeros((5, 6))
    v[:, 2] = [1.0, 2.0, 3.0, 10.0, 0.5]
    v[:, 4] = 0.1
    poses = geometry.relative_to_absolute(geometry.vec_to_se3(v))
    assert inference.median_step(Trajectory(poses)) == pytest.approx(2.0)
    assert inference.median_step(poses) == pytest.approx(2.0)
    assert inference.median_step_of_motions(v) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        inference.median_step(poses[:1])


def test_step_scale_against_ground_truth(tmp_kitti, system):
    root = tmp_kitti(sequences={"00": 6, "12": 5}, size=(S, 2 * S), gt=("00",))
    kitti = KittiOdometry(root)
    out = inference.step_scale(system, kitti, ["00", "12"], S, S, stride=2, batch_size=4, device="cpu")
    gt = kitti.ground_truth("00").poses
    steps = np.linalg.norm(geometry.absolute_to_relative(gt)[[0, 2, 4], :3, 3], axis=1)
    assert out["gt_median_step_m"] == pytest.approx(float(np.median(steps)))
    assert set(out["median_step_per_sequence"]) == {"00", "12"} and set(out["gt_median_step_per_sequence"]) == {"00"}
    assert out["steps_used"] == 3 + 2 and out["step_stride"] == 2
    pred = np.concatenate([inference.predict_relative_pairs(system, kitti.sequence(n), s, S, S, device="cpu")
                           for n, s in (("00", [0, 2, 4]), ("12", [0, 2]))])
    assert out["median_step_m"] == pytest.approx(float(np.median(np.linalg.norm(pred[:, :3], axis=1))), rel=1e-5)
    assert out["step_scale_ratio"] == pytest.approx(out["median_step_m"] / out["gt_median_step_m"])


# ---- the stage ------------------------------------------------------------------------------------------------

def _project(tmp_kitti, tmp_path, train_over=None):
    root = tmp_kitti(sequences={"00": 4, "01": 4, "09": 4, "10": 3}, size=(S, 2 * S), depth=True,
                     gt=("00", "01", "09", "10"))
    proj = tmp_path / "proj"
    proj.mkdir()
    train = {"epochs": 1, "batch_size": 2, "num_workers": 0, "log_every": 1, "disp_image_every": 1}
    train.update(train_over or {})
    params = {
        "seed": 0, "device": "cpu", "num_threads": 1,
        "dataset": {"root": str(root), "train_sequences": ["00", "01"], "test_sequences": ["09", "10"]},
        "pretrain": {"common": {"height": S, "width": S, "cache": "memory", "inference_batch_size": 4,
                                "step_stride": 1, "train": train},
                     "monodepth2": {}, "scdepth": {"train": {"batch_size": 1, "max_steps_per_epoch": 2}}},
    }
    (proj / "params.yaml").write_text(yaml.safe_dump(params))
    return proj


def _stage(proj, system, env_over=None, **kw):
    env = {**os.environ, "MOTIONHINT_TRACKING": "0", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
           **(env_over or {})}
    return subprocess.run([sys.executable, str(REPO / "stages" / "pretrain.py"), "--system", system, "--no-progress"],
                          cwd=proj, env=env, capture_output=True, text=True, timeout=300, **kw)


MODEL_FILES = {"monodepth2": ["encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth"],
               "scdepth": ["dispnet_model_best.pth.tar", "exp_pose_model_best.pth.tar"]}


def _check_stage_outputs(proj, name, steps):
    model = proj / "models" / "pretrain" / name
    for f in MODEL_FILES[name] + ["system.json", "train_history.json"]:
        assert (model / f).is_file(), f
    for seq, n in (("09", 4), ("10", 3)):
        traj = read_trajectory(model / "trajectories" / f"{seq}.txt", "kitti")
        assert len(traj) == n and np.allclose(traj.poses[0], np.eye(4))
        with np.load(model / "depth" / f"{seq}.npz") as z:
            assert z["depth"].shape == (n, S, S) and z["depth"].dtype == np.float16
            assert list(z["frames"]) == list(range(n))
    m = json.loads((proj / "metrics" / "pretrain" / f"{name}.json").read_text())
    assert m["system"] == name and m["steps"] == steps and m["final_loss"] > 0
    assert m["median_step_m"] > 0 and m["gt_median_step_m"] > 0
    assert set(m["median_step_per_sequence"]) == {"00", "01"}
    assert set(m["depth"]["per_sequence"]) == {"09", "10"} and "abs_rel" in m["depth"]["mean"]
    assert not (proj / "models" / ".resume" / f"pretrain-{name}").exists()      # removed after success
    return m


@pytest.mark.slow
def test_pretrain_stage_from_a_checkpoint_folder(tmp_kitti, tmp_path):
    proj = _project(tmp_kitti, tmp_path)
    start = tmp_path / "published"
    seed_everything(5)
    build_system("monodepth2", SystemConfig(height=S, width=S)).save(start)
    for f in ("system.json",):                       # a published folder has only the native files
        (start / f).unlink()
    params = yaml.safe_load((proj / "params.yaml").read_text())
    params["pretrain"]["monodepth2"]["init_from"] = str(start)
    (proj / "params.yaml").write_text(yaml.safe_dump(params))
    proc = _stage(proj, "monodepth2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = _check_stage_outputs(proj, "monodepth2", steps=2)
    assert m["init_from"] == str(start)
    hist = json.loads((proj / "models" / "pretrain" / "monodepth2" / "train_history.json").read_text())
    assert len(hist["loss"]) == 2


@pytest.mark.slow
def test_pretrain_stage_scdepth_from_scratch(tmp_kitti, tmp_path):
    proj = _project(tmp_kitti, tmp_path)
    proc = _stage(proj, "scdepth")
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = _check_stage_outputs(proj, "scdepth", steps=2)
    assert m["init_from"] is None and m["batch_size"] == 1


def test_pretrain_stage_bad_params(tmp_kitti, tmp_path):
    proj = _project(tmp_kitti, tmp_path, train_over={"epoch": 3})
    proc = _stage(proj, "monodepth2")
    assert proc.returncode == 2
    assert "error: params.yaml: pretrain.common.train: unknown key 'epoch'" in proc.stderr


@pytest.mark.slow
def test_pretrain_stage_sigterm_then_resume(tmp_kitti, tmp_path):
    """SIGTERM from outside: the stage saves, exits 143 with a message; running again resumes and finishes."""
    proj = _project(tmp_kitti, tmp_path, train_over={"epochs": 3, "batch_size": 1, "checkpoint_every": 1})
    env = {**os.environ, "MOTIONHINT_TRACKING": "0", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, str(REPO / "stages" / "pretrain.py"), "--system", "monodepth2",
                          "--no-progress"], cwd=proj, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    ckpt = proj / "models" / ".resume" / "pretrain-monodepth2" / "last.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.2)
    assert ckpt.exists(), p.communicate()[1][-3000:]
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=240)
    assert p.returncode == 143, err[-3000:]
    assert "training stopped by SIGTERM" in err and "run again to resume" in err
    assert not (proj / "models" / "pretrain" / "monodepth2").exists()      # nothing half-written
    proc = _stage(proj, "monodepth2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resuming from" in proc.stderr
    m = json.loads((proj / "metrics" / "pretrain" / "monodepth2.json").read_text())
    assert m["steps"] == 3 * 4
