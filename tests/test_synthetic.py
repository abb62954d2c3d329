"""The synthetic benchmark as written to disk: layout, depth, determinism, simulated ORB-SLAM2, photometry."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from motionhint.kitti import KittiOdometry, read_calib, read_times
from motionhint.synthetic.benchmark import GROUND_TRUTH, render_benchmark
from motionhint.synthetic.params import synthesize_params
from motionhint.trajectory import read_trajectory

TINY = {"sequences": 12, "frames": 24, "height": 32, "width": 96, "min_length_m": {},
        "world": {"view_distance": 60.0, "field_cell": 2.0}}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "data"
    p = synthesize_params(TINY)
    manifest, _ = render_benchmark(p, seed=3, out=root)
    return root, p, manifest


def test_layout_reads_back_with_the_kitti_reader(bench):
    root, p, manifest = bench
    ds = KittiOdometry(root)
    names = [f"{i:02d}" for i in range(12)]
    assert ds.sequences() == names
    assert manifest["frames_total"] == 12 * 24
    for name in names:
        seq = ds.sequence(name)
        assert seq.num_frames == manifest["sequences"][name]["frames"] == 24
        assert seq.image_size == (32, 96)
        img = seq.load_image(5)
        assert img.shape == (32, 96, 3) and img.dtype == np.uint8 and img.std() > 5
        t = seq.times
        np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-9)
        d = seq.load_depth(5)
        assert d.shape == (32, 96) and d.dtype == np.float32
        assert (d > 0).mean() > 0.3 and d.max() < 65.6
        K = seq.intrinsics()
        np.testing.assert_allclose(K, [[0.58 * 96, 0, 48], [0, 1.92 * 32, 16], [0, 0, 1]])
        calib = seq.calib
        t = {i: np.linalg.solve(calib[f"P{i}"][:, :3], calib[f"P{i}"][:, 3]) for i in range(4)}
        assert t[0] == pytest.approx([0, 0, 0]) and t[1] == pytest.approx([-0.54, 0, 0])
        assert t[2][0] == pytest.approx(0.06) and abs(t[2][1]) < 0.01 and abs(t[2][2]) < 0.01
        assert t[2][0] - t[3][0] == pytest.approx(0.54)            # camera 3 is 0.54 m right of camera 2
        gt = ds.ground_truth(name)
        if name in GROUND_TRUTH:
            assert gt is not None and len(gt) == 24
            np.testing.assert_allclose(gt.poses[0], np.eye(4), atol=1e-12)
            assert not (root / "diagnostics" / "poses" / f"{name}.txt").exists()
        else:
            assert gt is None
            diag = read_trajectory(root / "diagnostics" / "poses" / f"{name}.txt", "kitti")
            assert len(diag) == 24
        assert (root / "orbslam2" / name / "KeyFrameTrajectory.txt").is_file()
    assert manifest["seed"] == 3 and manifest["image_size"] == [32, 96]
    assert not any(p.name.endswith(".tmp") or p.name.startswith(".") for p in root.parent.iterdir() if p != root)


def _cam2_rays(K: np.ndarray, v: int, us: np.ndarray) -> np.ndarray:
    return (np.linalg.inv(K) @ np.stack([us, np.full_like(us, v), np.ones_like(us)]).astype(np.float64)).T


def test_depth_of_road_pixels_is_the_ray_plane_intersection(bench):
    """From the files alone: pose (poses/NN.txt) + calib (P2) + road plane (manifest) -> depth_2 of the road ahead."""
    root, p, manifest = bench
    ds = KittiOdometry(root)
    checked = 0
    for name in sorted(manifest["sequences"]):
        seq = ds.sequence(name)
        calib = read_calib(seq.path / "calib.txt")
        K = calib["P2"][:, :3]
        c2 = -np.linalg.solve(K, calib["P2"][:, 3])           # camera 2's centre in camera 0's frame
        gtp = root / manifest["sequences"][name]["ground_truth"]
        poses = read_trajectory(gtp, "kitti").poses
        n, d0 = np.array(manifest["sequences"][name]["ground_plane"][:3]), manifest["sequences"][name]["ground_plane"][3]
        us = np.arange(40, 56)                                 # the lane ahead: no object stands there
        v = 31
        for k in (0, 11, 23):
            G = poses[k]
            o = G[:3, :3] @ c2 + G[:3, 3]
            rays = _cam2_rays(K, v, us) @ G[:3, :3].T
            s = -(o @ n + d0) / (rays @ n)
            depth = seq.load_depth(k)[v, us]
            np.testing.assert_allclose(depth, s, atol=1e-3, err_msg=f"sequence {name} frame {k}")
            checked += len(us)
    assert checked == 12 * 3 * 16


def test_two_runs_are_byte_identical(tmp_path):
    p = synthesize_params({**TINY, "sequences": 2, "frames": 20})
    a, b = tmp_path / "a", tmp_path / "b"
    render_benchmark(p, seed=11, out=a)
    render_benchmark(synthesize_params({**TINY, "sequences": 2, "frames": 20, "workers": 2}), seed=11, out=b)
    files_a = sorted(f.relative_to(a) for f in a.rglob("*") if f.is_file())
    files_b = sorted(f.relative_to(b) for f in b.rglob("*") if f.is_file())
    assert files_a == files_b and len(files_a) > 80
    for f in files_a:                      # (b ran in two worker processes: the same bytes)
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    # another seed gives another drive
    c = tmp_path / "c"
    render_benchmark(p, seed=12, out=c)
    assert (a / "poses" / "00.txt").read_bytes() != (c / "poses" / "00.txt").read_bytes()


def test_depth_only_for_the_listed_sequences_and_nothing_else_changes(tmp_path):
    """``depth_sequences`` drops the other sequences' depth_2 folders; every other file is byte for byte the one
    written with depth for all (the images, poses and ORB-SLAM2 files do not depend on which depth is written)."""
    a, b = tmp_path / "a", tmp_path / "b"
    render_benchmark(synthesize_params({**TINY, "sequences": 2, "frames": 20}), seed=11, out=a)
    manifest, _ = render_benchmark(synthesize_params({**TINY, "sequences": 2, "frames": 20,
                                                      "depth_sequences": ["01"]}), seed=11, out=b)
    files_a = {f.relative_to(a) for f in a.rglob("*") if f.is_file()}
    files_b = {f.relative_to(b) for f in b.rglob("*") if f.is_file()}
    assert files_a - files_b == {f for f in files_a if f.parts[:3] == ("sequences", "00", "depth_2")} != set()
    assert not (b / "sequences" / "00" / "depth_2").exists()
    assert KittiOdometry(b).sequence("00").load_depth(3) is None
    assert KittiOdometry(b).sequence("01").load_depth(3) is not None
    assert manifest["depth"]["sequences"] == ["01"]
    for f in files_b - {Path("manifest.json")}:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    with pytest.raises(Exception, match="depth_sequences"):
        synthesize_params({**TINY, "depth_sequences": ["9"]})


_LINE = re.compile(r"^\d+\.\d{6}( -?\d+\.\d{7}){7}$")


def test_simulated_orbslam2_files_are_tum_keyframe_files(bench):
    root, p, manifest = bench
    for name in sorted(manifest["sequences"]):
        path = root / "orbslam2" / name / "KeyFrameTrajectory.txt"
        lines = path.read_text().splitlines()
        assert lines and all(_LINE.match(line) for line in lines), name
        traj = read_trajectory(path, "tum")
        times = read_times(root / "sequences" / name / "times.txt")
        idx = np.searchsorted(times, traj.stamps - 1e-6)
        assert np.all(np.abs(times[idx] - traj.stamps) < 5e-7), name       # stamps are times.txt values
        assert np.all(np.diff(idx) >= 1)
        assert idx[0] >= min(p.orbslam2.init_frames[0], 24 // 5)          # late initialisation
        np.testing.assert_allclose(traj.poses[0], np.eye(4), atol=2e-7)    # world = first keyframe
        info = manifest["sequences"][name]["orbslam2"]
        assert info["keyframes"] == len(traj) and info["simulated"] is True
        assert info["bad"] == (name in ("01", "08"))


def test_consecutive_frames_are_similar_but_not_equal(bench):
    root, _, manifest = bench
    seq = KittiOdometry(root).sequence("01")                  # highway: moving from the first frame
    imgs = np.stack([seq.load_image(i).astype(np.float64) / 255.0 for i in range(seq.num_frames)])
    consecutive = np.abs(np.diff(imgs, axis=0)).mean(axis=(1, 2, 3))
    apart = np.abs(imgs[10:] - imgs[:-10]).mean(axis=(1, 2, 3))
    assert np.all(consecutive > 1e-4), consecutive
    assert consecutive.max() < 0.06, consecutive
    assert apart.mean() > 1.5 * consecutive.mean()


def test_frames_warp_onto_each_other_with_the_true_depth_and_pose(bench):
    """Depth, poses, calibration and shading agree: warping frame k+1 onto frame k with the ground-truth
    depth of k and the relative pose leaves a much smaller photometric error than not warping at all."""
    import cv2

    root, _, manifest = bench
    ds = KittiOdometry(root)
    for name in ("01", "03"):
        seq = ds.sequence(name)
        K = seq.intrinsics()
        calib = seq.calib
        off = np.eye(4)
        off[:3, 3] = -np.linalg.solve(calib["P2"][:, :3], calib["P2"][:, 3])
        G = read_trajectory(root / manifest["sequences"][name]["ground_truth"], "kitti").poses
        H, W = seq.image_size
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        warped_err, plain_err = [], []
        for k in range(2, seq.num_frames - 1, 3):
            I0 = seq.load_image(k).astype(np.float32) / 255
            I1 = seq.load_image(k + 1).astype(np.float32) / 255
            D = seq.load_depth(k).astype(np.float64)
            P = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])) * D.ravel()
            T = np.linalg.inv(G[k + 1] @ off) @ (G[k] @ off)
            q = K @ (T[:3, :3] @ P + T[:3, 3:4])
            x = (q[0] / q[2]).reshape(H, W).astype(np.float32)
            y = (q[1] / q[2]).reshape(H, W).astype(np.float32)
            warped = cv2.remap(I1, x, y, cv2.INTER_LINEAR)
            ok = (D > 0) & (x > 1) & (x < W - 2) & (y > 1) & (y < H - 2)
            warped_err.append(np.abs(warped - I0).mean(axis=2)[ok].mean())
            plain_err.append(np.abs(I1 - I0).mean(axis=2)[ok].mean())
        assert np.mean(warped_err) < 0.03 and np.mean(warped_err) < 0.7 * np.mean(plain_err), \
            (name, np.mean(warped_err), np.mean(plain_err))


def test_a_failed_run_leaves_nothing(tmp_path, monkeypatch):
    from motionhint.synthetic import benchmark

    calls = []
    real = benchmark.write_sequence

    def failing(root, plan, *a, **k):
        calls.append(plan.name)
        if plan.name == "01":
            raise RuntimeError("disk full")
        return real(root, plan, *a, **k)

    monkeypatch.setattr(benchmark, "write_sequence", failing)
    p = synthesize_params({**TINY, "sequences": 3, "frames": 20})
    with pytest.raises(RuntimeError):
        benchmark.render_benchmark(p, seed=0, out=tmp_path / "out")
    assert calls == ["00", "01"]
    assert list(tmp_path.iterdir()) == []


def test_cli_writes_a_benchmark(tmp_path, capsys):
    from motionhint.cli import main

    out = tmp_path / "cli"
    rc = main(["synthesize", "--out", str(out), "--sequences", "1", "--frames", "20", "--height", "32",
               "--width", "64", "--seed", "5", "--stereo", "--params", str(tmp_path / "absent.yaml")])
    assert rc == 0
    ds = KittiOdometry(out)
    seq = ds.sequence("00")
    assert ds.sequences() == ["00"] and seq.image_size == (32, 64)
    left, right = seq.load_image(10, 2).astype(float), seq.load_image(10, 3).astype(float)
    assert right.shape == left.shape and 0 < np.abs(left - right).mean() < 60     # the same scene, 0.54 m apart
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 5 and manifest["frames_total"] == 20
    assert "frames/s" in capsys.readouterr().out


def test_cli_rejects_bad_params_before_any_work(tmp_path, capsys):
    from motionhint.cli import main

    out = tmp_path / "never"
    rc = main(["synthesize", "--out", str(out), "--height", "33", "--params", str(tmp_path / "absent.yaml")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "synthesize.height" in err and "even" in err
    assert not out.exists()
    params = tmp_path / "params.yaml"
    params.write_text("seed: 1\nsynthesize:\n  width: 100\n")
    rc = main(["synthesize", "--out", str(out), "--params", str(params)])
    assert rc == 2 and "multiple of 32" in capsys.readouterr().err
    assert not out.exists()
