"""The parts of the synthetic benchmark: params, vehicle motion, world, renderer, simulated ORB-SLAM2."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from motionhint import geometry
from motionhint.errors import ParamsError
from motionhint.synthetic import motion
from motionhint.synthetic.benchmark import SequencePlan, _trim, camera_offset, intrinsics, plan_sequence, sequence_plans
from motionhint.synthetic.ground import FIELD_D
from motionhint.synthetic.layout import CHARACTERS
from motionhint.synthetic.orbslam_sim import OrbSlamParams, simulate_orbslam
from motionhint.synthetic.params import synthesize_params
from motionhint.synthetic.render import Renderer
from motionhint.synthetic.roads import STYLES
from motionhint.synthetic.scene import MAT_FACADE, MAT_HOUSE, build_scene
from motionhint.synthetic.textures import MipAtlas, noise_tile

ROOT = Path(__file__).resolve().parents[1]


# --- params -------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("section, message", [
    ({"height": 33}, "synthesize.height: must be even"),
    ({"width": 100}, "synthesize.width: must be a multiple of 32"),
    ({"height": 0}, "synthesize.height: must be >= 32"),
    ({"frames": -5}, "synthesize.frames"),
    ({"sequences": 0}, "synthesize.sequences"),
    ({"sequences": 23}, "synthesize.sequences"),
    ({"min_frames": 10}, "synthesize.min_frames"),
    ({"max_frames": 100}, "synthesize.max_frames"),
    ({"frame_scale": 0}, "synthesize.frame_scale"),
    ({"colour": 1}, "unknown key 'colour'"),
    ({"height": "96"}, "synthesize.height: expected an integer"),
    ({"min_length_m": {"9": 100.0}}, "synthesize.min_length_m"),
    ({"png_compression": 10}, "synthesize.png_compression"),
    ({"vehicle": {"max_speed": -1.0}}, "synthesize.vehicle.max_speed"),
    ({"vehicle": {"accel_noise": -0.1}}, "synthesize.vehicle.accel_noise"),
    ({"vehicle": {"roughness_length_m": 0.0}}, "synthesize.vehicle.roughness_length_m"),
    ({"extend_factor": 0.5}, "synthesize.extend_factor"),
    ({"render": {"box_layers": 0}}, "synthesize.render.box_layers"),
    ({"render": {"texture_size": 1000}}, "synthesize.render.texture_size"),
    ({"world": {"building_gap": 2.0}}, "synthesize.world.building_gap"),
    ({"orbslam2": {"keyframe_gap": [3, 2]}}, "synthesize.orbslam2.keyframe_gap"),
    ({"orbslam2": {"bad_sequences": ["1"]}}, "synthesize.orbslam2.bad_sequences"),
])
def test_bad_params_raise(section, message):
    with pytest.raises(ParamsError, match=re.escape(message)):
        synthesize_params(section)


def _profile(name: str) -> dict:
    from motionhint.profiles import deep_merge

    base = yaml.safe_load((ROOT / "params.yaml").read_text())["synthesize"]
    if name == "default":
        return base
    over = yaml.safe_load((ROOT / "profiles" / name / "synthesize.yaml").read_text())["synthesize"]
    return deep_merge(base, over)


def test_params_of_the_profiles_are_valid():
    p = synthesize_params(_profile("default"))
    assert (p.height, p.width) == (192, 640) and p.sequences == 22
    total = sum(pl.frames for pl in sequence_plans(p))
    assert 2000 <= total <= 8000
    smoke = synthesize_params(_profile("smoke"))
    assert (smoke.height, smoke.width) == (32, 96)
    paper = synthesize_params(_profile("paper"))
    assert (paper.height, paper.width) == (192, 640)
    assert [pl.frames for pl in sequence_plans(paper)][:3] == [4541, 1101, 4661]
    assert all(pl.min_length == 0 for pl in sequence_plans(paper))


def test_smoke_test_sequences_are_long_enough_for_segment_metrics():
    p = synthesize_params(_profile("smoke"))
    plans = {pl.name: pl for pl in sequence_plans(p)}
    assert all(60 <= pl.frames <= 140 for pl in plans.values())
    for name in ("09", "10"):
        _, drive, _ = plan_sequence(plans[name], p, seed=0)
        assert drive.path_length >= 120.0, (name, drive.path_length)
        assert len(drive) <= plans[name].max_frames == int(np.ceil(p.extend_factor * plans[name].frames))
        assert len(drive) <= 3 * plans[name].frames                # the smoke profile stays small


# --- vehicle motion -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("character", CHARACTERS)
def test_drives_respect_the_vehicle_model(character):
    p = synthesize_params({})
    plan = SequencePlan("05", character, 250, 0.0, 250)
    layout, drive, _ = plan_sequence(plan, p, seed=2)
    vp = p.vehicle
    assert len(drive) == 250
    np.testing.assert_allclose(np.diff(drive.times), 0.1)
    assert drive.speed.min() >= 0 and drive.speed.max() <= vp.max_speed + 1e-9
    acc = np.diff(drive.speed) / 0.1
    assert acc.max() <= vp.accel * 1.05 and acc.min() >= -vp.brake * 1.05
    h = drive.cam_to_map[:, 2, 3]
    assert np.all(np.abs(h - vp.camera_height) < 0.06), (h.min(), h.max())
    assert np.degrees(np.abs(drive.pitch)).max() < 3.0 and np.degrees(np.abs(drive.roll)).max() < 3.0
    # the camera looks forward along the motion, its y axis points down
    R = drive.cam_to_map[:, :3, :3]
    assert np.all(R[:, 2, 1] < -0.99)                      # camera y . world up = -1 (down)
    moving = drive.speed > 2.0
    vel = np.diff(drive.cam_to_map[:, :3, 3], axis=0)
    fwd = R[:-1, :, 2]
    cosang = np.sum(vel * fwd, axis=1) / np.maximum(np.linalg.norm(vel, axis=1), 1e-9)
    # the camera sits ahead of the rear axle: in a turn its velocity points atan(camera_forward * yaw rate / v)
    # inwards of its axis (~15 deg in a tight urban turn); pitch and heave from the road tilt it a little more
    ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    w, v = 0.5 * (drive.yaw_rate[:-1] + drive.yaw_rate[1:]), 0.5 * (drive.speed[:-1] + drive.speed[1:])
    slip = np.degrees(np.arctan2(vp.camera_forward * np.abs(w), v))
    assert np.all(np.abs(ang - slip)[moving[:-1]] < 4.0)
    assert np.all(cosang[moving[:-1]] > 0.95)
    # it stays on its lane: close to the planned path
    from scipy.spatial import cKDTree

    dev, _ = cKDTree(layout.route).query(drive.position)
    # (the rear axle cuts a tight urban corner by up to ~1 m; the driver's steering error adds a little)
    assert dev.max() < 1.2 and np.median(dev) < 0.2
    G = motion.kitti_poses(drive.cam_to_map)
    np.testing.assert_allclose(G[0], np.eye(4), atol=1e-12)
    if character == "highway":
        assert drive.speed.mean() > 11.0


def test_urban_drives_turn_and_stop_at_junctions():
    p = synthesize_params({})
    stopped, turning = 0, 0
    for seed in range(3):
        _, drive, _ = plan_sequence(SequencePlan("00", "urban", 400, 0.0, 400), p, seed=seed)
        stopped += int(np.sum(drive.speed < 0.05))
        turning += int(np.sum(np.degrees(np.abs(drive.yaw_rate)) > 10.0))
    assert stopped > 10 and turning > 10


# --- the renderer -------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def street():
    p = synthesize_params({})
    plan = SequencePlan("07", "urban", 60, 0.0, 60)
    layout, drive, (rng_scene, _) = plan_sequence(plan, p, seed=4)
    scene = build_scene(_trim(layout, drive.route_progress, 120.0), rng_scene, p.world)
    H, W = 96, 320
    K = intrinsics(H, W)
    return scene, drive, Renderer(scene, K, H, W, p.render), K


def _rays(K, H, W, T):
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    return (T[:3, :3] @ d).T.reshape(H, W, 3)


def test_depth_is_the_exact_hit_of_every_surface(street):
    scene, drive, r, K = street
    H, W = r.H, r.W
    counts = np.zeros(4, dtype=int)
    for k in (0, 30, 59):
        T = drive.cam_to_map[k] @ camera_offset(2)
        rgb, depth, kind, solid = r.render(T, return_kind=True)
        d = _rays(K, H, W, T)
        C = T[:3, 3]
        assert np.all((depth > 0) == (kind >= 0))
        g = kind == 0
        t_ground = -C[2] / d[..., 2]
        np.testing.assert_allclose(depth[g], t_ground[g], rtol=2e-5)
        P = C[None, None, :] + depth[..., None] * d                        # hit points in the map frame
        b = kind == 1
        bid = solid[b]
        bx = scene.boxes
        rx, ry = P[b][:, 0] - bx["x"][bid], P[b][:, 1] - bx["y"][bid]
        pa = np.abs(rx * bx["cos"][bid] + ry * bx["sin"][bid]) - bx["ha"][bid]
        pb = np.abs(-rx * bx["sin"][bid] + ry * bx["cos"][bid]) - bx["hb"][bid]
        pz = np.maximum(bx["z0"][bid] - P[b][:, 2], P[b][:, 2] - bx["z1"][bid])
        gap = np.max(np.stack([pa, pb, pz]), axis=0)                       # 0 on the box surface
        assert np.all(np.abs(gap) < 1e-3 * np.maximum(depth[b], 1.0)), np.abs(gap).max()
        c = kind == 2
        cid = solid[c]
        cy = scene.cylinders
        rad = np.hypot(P[c][:, 0] - cy["x"][cid], P[c][:, 1] - cy["y"][cid]) - cy["r"][cid]
        pz = np.maximum(cy["z0"][cid] - P[c][:, 2], P[c][:, 2] - cy["z1"][cid])
        gap = np.maximum(rad, pz)
        assert np.all(np.abs(gap) < 1e-3 * np.maximum(depth[c], 1.0)), np.abs(gap).max()
        counts += [np.sum(kind == -1), g.sum(), b.sum(), c.sum()]
    assert np.all(counts > 0), counts


def test_rendering_is_deterministic_and_small_motions_change_little(street):
    scene, drive, r, K = street
    T = drive.cam_to_map[40] @ camera_offset(2)
    a, da = r.render(T)
    b, db = r.render(T.copy())
    assert np.array_equal(a, b) and np.array_equal(da, db)
    r2 = Renderer(scene, K, r.H, r.W, r.p)
    c, _ = r2.render(T)
    assert np.array_equal(a, c)
    diffs = []
    for step in (0.02, 0.1, 0.5):
        S = T.copy()
        S[:3, 3] += step * T[:3, 2]                 # move forward along the optical axis
        m, _ = r.render(S)
        diffs.append(np.abs(m.astype(float) - a.astype(float)).mean() / 255.0)
    assert 0 < diffs[0] < 0.01 and diffs[0] < diffs[1] < diffs[2], diffs


def test_textures_have_detail_at_every_scale_and_filter_by_footprint():
    tile = noise_tile(256, seed=1)
    assert tile.shape == (256, 256) and abs(tile.mean()) < 1e-9 and tile.std() == pytest.approx(1.0)
    # tileable: opposite borders are as similar as neighbouring rows
    assert np.abs(tile[0] - tile[-1]).mean() < 1.5 * np.abs(tile[0] - tile[1]).mean()
    atlas = MipAtlas(tile)
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1000, 20000).astype(np.float32)
    v = rng.uniform(0, 1000, 20000).astype(np.float32)
    spread = [atlas.sample(u, v, np.full_like(u, fp)).std() for fp in (1.0, 4.0, 16.0, 64.0, 512.0)]
    assert all(a > b for a, b in zip(spread, spread[1:])), spread        # wider footprints: smoother
    assert spread[3] > 0.1 * spread[0]                                      # coarse scales keep contrast
    assert spread[-1] < 0.05
    # sampling is periodic over the tile
    # (OpenCV interpolates at 1/32 texel: a rounding flip may change a few values slightly)
    diff = np.abs(atlas.sample(u, v, np.full_like(u, 2.0)) - atlas.sample(u + 256, v - 512, np.full_like(u, 2.0)))
    assert np.mean(diff < 1e-4) > 0.999 and diff.max() < 0.1


# --- the world --------------------------------------------------------------------------------------------------

def test_objects_keep_off_the_roads():
    p = synthesize_params({})
    _, drive, _ = plan_sequence(SequencePlan("00", "residential", 120, 0.0, 120), p, seed=9)
    layout = plan_sequence(SequencePlan("00", "residential", 120, 0.0, 120), p, seed=9)[0]
    scene = build_scene(_trim(layout, drive.route_progress, 150.0), np.random.default_rng(1), p.world)
    b = scene.boxes
    buildings = np.isin(b["mat"], [MAT_FACADE, MAT_HOUSE])
    assert buildings.sum() > 10
    # corners of the buildings are outside every road's asphalt and sidewalk
    corners = []
    for sa in (-1, 1):
        for sb in (-1, 1):
            corners.append(np.stack([b["x"] + sa * b["ha"] * b["cos"] - sb * b["hb"] * b["sin"],
                                     b["y"] + sa * b["ha"] * b["sin"] + sb * b["hb"] * b["cos"]], 1)[buildings])
    vals, rid = scene.field.sample(np.concatenate(corners))
    clear = np.array([STYLES[s].half_width + STYLES[s].sidewalk for s in scene.road_styles])
    assert np.all(vals[:, FIELD_D] >= clear[rid])
    # the drive stays on asphalt
    vals, rid = scene.field.sample(drive.position)
    half = np.array([STYLES[s].half_width for s in scene.road_styles])
    assert np.all(vals[:, FIELD_D] < half[rid])


# --- simulated ORB-SLAM2 --------------------------------------------------------------------------------------------

def _long_drive(n=900, seed=0):
    p = synthesize_params({})
    _, drive, _ = plan_sequence(SequencePlan("03", "country", n, 0.0, n), p, seed=seed)
    return motion.kitti_poses(drive.cam_to_map), drive.times


def _relative_drift(gt, maps):
    """Mean over maps of the 7-dof-aligned position RMSE divided by the map's path length."""
    out = []
    for m in maps:
        g = gt[m.frames, :3, 3]
        R, t, s = geometry.umeyama(m.poses[:, :3, 3], g, with_scale=True)
        est = (s * (R @ m.poses[:, :3, 3].T)).T + t
        length = np.sum(np.linalg.norm(np.diff(g, axis=0), axis=1))
        out.append(np.sqrt(np.mean(np.sum((est - g) ** 2, axis=1))) / max(length, 1e-9))
    return float(np.mean(out))


def test_bad_sequences_drift_much_more():
    gt, times = _long_drive()
    prm = OrbSlamParams(loss_per_1000_frames=0.0)
    good = np.mean([_relative_drift(gt, simulate_orbslam(gt, times, np.random.default_rng(s), prm)) for s in range(4)])
    bad = np.mean([_relative_drift(gt, simulate_orbslam(gt, times, np.random.default_rng(s), prm, bad=True))
                   for s in range(4)])
    assert bad > 4 * good, (good, bad)
    assert good < 0.02


def test_tracking_loss_starts_a_new_map_with_a_new_scale():
    gt, times = _long_drive()
    prm = OrbSlamParams(loss_per_1000_frames=8.0, loss_gap=(15, 15))
    maps = simulate_orbslam(gt, times, np.random.default_rng(1), prm)
    assert len(maps) >= 2
    for a, b in zip(maps, maps[1:]):
        assert b.frames[0] - a.frames[-1] >= 15                     # a gap without keyframes
        np.testing.assert_allclose(b.poses[0], np.eye(4))           # a new world frame
    assert len({round(m.scale, 9) for m in maps}) == len(maps)
    # keyframes: every few frames, denser in turns, none at the start
    f = np.concatenate([m.frames for m in maps])
    assert f[0] >= 6 and np.all(np.diff(f) >= 1)
    gaps = np.diff(maps[0].frames)
    assert gaps.max() <= 12 and np.median(gaps) <= 5
    # scale drift: the per-step scale differs from the start scale by a few percent only
    m = maps[0]
    est = np.linalg.norm(np.diff(m.poses[:, :3, 3], axis=0), axis=1)
    true = np.linalg.norm(np.diff(gt[m.frames, :3, 3], axis=0), axis=1)
    ratio = est[true > 0.5] / true[true > 0.5] / m.scale
    assert 0.7 < np.median(ratio) < 1.3

