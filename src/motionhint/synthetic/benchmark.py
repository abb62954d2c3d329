"""Writes the embedded synthetic benchmark in KITTI odometry layout.

Layout under the output folder::

    sequences/NN/image_2/NNNNNN.png     RGB, camera 2 (image_3: camera 3, 0.54 m to its right, when stereo)
    sequences/NN/depth_2/NNNNNN.png     uint16 z-depth of camera 2 in millimetres, 0 = no depth (sky, > 65.535 m);
                                        the sequences of ``depth_sequences`` only (empty: every sequence)
    sequences/NN/calib.txt              P0..P3 (KITTI-like offsets of the four cameras) and Tr
    sequences/NN/times.txt              10 Hz
    poses/NN.txt                        ground truth of 00..10 (camera 0, KITTI convention: first pose identity)
    diagnostics/poses/NN.txt            ground truth of 11..21 (for diagnostics only; training never reads it)
    orbslam2/NN/KeyFrameTrajectory.txt  simulated monocular ORB-SLAM2 keyframes (see orbslam_sim)
    manifest.json                       the params, the seed, frame counts and per-sequence facts

The ground truth is camera 0's pose like KITTI's; cameras 2 and 3 are rigidly offset from it as their
projection matrices P2 and P3 say (``P_i = K [I | t_i]``: camera i sits at ``-t_i`` in camera 0's frame).
Sequence NN takes KITTI's frame count and character (urban, highway, residential, ...) of sequence NN.
Each sequence draws its road network, drive, objects and ORB-SLAM2 errors from its own random streams
(seeded by the seed and the sequence number), so the trajectories do not depend on the image size.
The whole folder is written atomically: a failed run leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from motionhint.config import to_dict
from motionhint.fileio import atomic_dir, atomic_path, write_json
from motionhint.synthetic.layout import Layout, plan_layout, top_speed
from motionhint.synthetic.motion import Drive, kitti_poses, simulate_drive
from motionhint.synthetic.orbslam_sim import simulate_orbslam, write_keyframe_trajectory
from motionhint.synthetic.params import SynthesizeParams, writes_depth
from motionhint.synthetic.render import Renderer
from motionhint.synthetic.scene import build_scene

# (name, KITTI frame count, character)
KITTI_SEQUENCES: tuple[tuple[str, int, str], ...] = (
    ("00", 4541, "urban"), ("01", 1101, "highway"), ("02", 4661, "residential"), ("03", 801, "country"),
    ("04", 271, "straight"), ("05", 2761, "residential"), ("06", 1101, "loop"), ("07", 1101, "urban"),
    ("08", 4071, "residential"), ("09", 1591, "country"), ("10", 1201, "country"),
    ("11", 921, "urban"), ("12", 1061, "highway"), ("13", 3281, "residential"), ("14", 631, "urban"),
    ("15", 1901, "residential"), ("16", 1731, "urban"), ("17", 491, "highway"), ("18", 1801, "residential"),
    ("19", 4981, "urban"), ("20", 831, "highway"), ("21", 2721, "highway"),
)
GROUND_TRUTH = frozenset(f"{i:02d}" for i in range(11))     # poses/NN.txt; the others go to diagnostics/
RATE_HZ = 10.0
BASELINE = 0.54
# t_i of P_i = K [I | t_i] (KITTI-like: camera 2 is 6 cm left of camera 0, camera 3 0.54 m right of camera 2)
CAMERA_T = {0: (0.0, 0.0, 0.0), 1: (-BASELINE, 0.0, 0.0), 2: (0.06, -0.001, 0.004), 3: (0.06 - BASELINE, 0.002, 0.005)}
TR_VELO_CAM = np.array([[0.0, -1.0, 0.0, -0.004], [0.0, 0.0, -1.0, -0.076], [1.0, 0.0, 0.0, -0.27]])


@dataclasses.dataclass(frozen=True)
class SequencePlan:
    name: str
    character: str
    frames: int
    min_length: float
    max_frames: int


def intrinsics(height: int, width: int) -> np.ndarray:
    """K of the rendered images: MonoDepth2's normalised KITTI intrinsics (0.58, 1.92, 0.5, 0.5) scaled."""
    return np.array([[0.58 * width, 0.0, 0.5 * width], [0.0, 1.92 * height, 0.5 * height], [0.0, 0.0, 1.0]])


def calibration(height: int, width: int) -> dict[str, np.ndarray]:
    K = intrinsics(height, width)
    calib = {f"P{i}": K @ np.hstack([np.eye(3), np.array(CAMERA_T[i])[:, None]]) for i in range(4)}
    calib["Tr"] = TR_VELO_CAM.copy()
    return calib


def camera_offset(side: int) -> np.ndarray:
    """4x4 pose of camera ``side`` in camera 0's frame (``cam_side_to_map = cam0_to_map @ offset``)."""
    T = np.eye(4)
    T[:3, 3] = -np.asarray(CAMERA_T[side], dtype=np.float64)
    return T


def sequence_plans(p: SynthesizeParams) -> list[SequencePlan]:
    plans = []
    for name, kitti_frames, character in KITTI_SEQUENCES[:p.sequences]:
        if p.frames > 0:
            n = p.frames
        else:
            n = int(np.clip(round(kitti_frames * p.frame_scale), p.min_frames, p.max_frames))
        min_len = float(p.min_length_m.get(name, 0.0))
        plans.append(SequencePlan(name, character, n, min_len,
                                  int(math.ceil(p.extend_factor * n)) if min_len > 0 else n))
    return plans


def _streams(seed: int, name: str) -> list[np.random.Generator]:
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(name), 0x5EC])
    return [np.random.default_rng(s) for s in ss.spawn(4)]


def plan_sequence(plan: SequencePlan, p: SynthesizeParams, seed: int) -> tuple[Layout, Drive, list[np.random.Generator]]:
    """The road network and the drive of one sequence (no rendering)."""
    rng_layout, rng_drive, rng_scene, rng_slam = _streams(seed, plan.name)
    length = plan.max_frames / RATE_HZ * min(p.vehicle.max_speed, top_speed(plan.character)) * 1.05 + 150.0
    layout = plan_layout(plan.character, length, rng_layout)
    drive = simulate_drive(layout, plan.frames, p.vehicle, rng_drive, rate_hz=RATE_HZ, min_length=plan.min_length,
                           max_frames=plan.max_frames)
    return layout, drive, [rng_scene, rng_slam]


def _trim(layout: Layout, progress: float, view: float) -> Layout:
    s = layout.route_s
    k = int(np.searchsorted(s, progress + view)) + 1
    return dataclasses.replace(layout, route=layout.route[:k], route_speed=layout.route_speed[:k])


def _png(img: np.ndarray, level: int) -> bytes:
    import cv2

    flags = [cv2.IMWRITE_PNG_COMPRESSION, int(level)]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):          # one fixed filter: twice as fast as the adaptive choice
        flags += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    ok, buf = cv2.imencode(".png", img, flags)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_png(depth_m: np.ndarray, level: int) -> bytes:
    from motionhint.kitti import DEPTH_SCALE

    mm = np.rint(depth_m.astype(np.float64) * DEPTH_SCALE)
    mm[(mm > 65535) | ~np.isfinite(mm) | (mm < 0)] = 0
    return _png(mm.astype(np.uint16), level)


def _ground_plane(cam0_to_map: np.ndarray) -> list[float]:
    """The road plane ``n . x + d = 0`` in the first camera's frame (the frame of the ground-truth poses)."""
    R, c = cam0_to_map[:3, :3], cam0_to_map[:3, 3]
    n = R.T @ np.array([0.0, 0.0, 1.0])
    return [float(n[0]), float(n[1]), float(n[2]), float(c[2])]


_JOB: dict[str, Any] = {}      # the frames being written: read by the worker processes (inherited by fork)


def _frame_job(i: int) -> list[tuple[int, bytes, bytes | None, float, float]]:
    """Render frame ``i`` of the current sequence for every camera; PNG bytes and timings."""
    out = []
    for s in _JOB["sides"]:
        a = time.perf_counter()
        rgb, depth = _JOB["renderers"][s].render(_JOB["poses"][i] @ camera_offset(s))
        b = time.perf_counter()
        img = _png(np.ascontiguousarray(rgb[..., ::-1]), _JOB["png"])
        dep = depth_png(depth, _JOB["png"]) if (s == 2 and _JOB["depth"]) else None
        out.append((s, img, dep, b - a, time.perf_counter() - b))
    return out


def _pool_worker_init() -> None:
    """A forked worker drops the stage's SIGTERM handler (it raises to unwind the stage): ``Pool.terminate``
    stops its workers with SIGTERM, and an idle worker that ran the inherited handler was seen to hang in its
    exit instead of ending, leaving the stage waiting for it."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _frames(n: int, workers: int):
    """The frame jobs in order, in ``workers`` forked processes (or in this process)."""
    import multiprocessing

    import cv2

    if workers <= 1 or n < 2 * workers or "fork" not in multiprocessing.get_all_start_methods():
        yield from map(_frame_job, range(n))
        return
    # OpenCV's own thread pool does not survive a fork: the workers inherit a single-threaded OpenCV
    # (set here, before forking; calling setNumThreads in a forked child can hang)
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with multiprocessing.get_context("fork").Pool(workers, initializer=_pool_worker_init) as pool:
            yield from pool.imap(_frame_job, range(n), chunksize=4)
    finally:
        cv2.setNumThreads(before)


def write_sequence(root: Path, plan: SequencePlan, p: SynthesizeParams, seed: int,
                   progress: Callable[[str], None] | None = None) -> tuple[dict[str, Any], dict[str, float]]:
    """Render and write one sequence under ``root``; returns its manifest entry and its timings."""
    from motionhint.kitti import write_calib, write_times
    from motionhint.trajectory import Trajectory, write_trajectory

    t0 = time.perf_counter()
    layout, drive, (rng_scene, rng_slam) = plan_sequence(plan, p, seed)
    scene = build_scene(_trim(layout, drive.route_progress, p.world.view_distance), rng_scene, p.world)
    t_world = time.perf_counter() - t0
    n = len(drive)
    H, W = p.height, p.width
    K = intrinsics(H, W)
    seq_dir = root / "sequences" / plan.name
    sides = [2, 3] if p.stereo else [2]
    renderers = {s: Renderer(scene, K, H, W, p.render, texture_seed=seed) for s in sides}
    for s in sides:
        (seq_dir / f"image_{s}").mkdir(parents=True, exist_ok=True)
    depth = writes_depth(p, plan.name)
    if depth:
        (seq_dir / "depth_2").mkdir(parents=True, exist_ok=True)
    t_render = t_write = 0.0
    workers = p.workers or (os.cpu_count() or 1)
    t_frames = time.perf_counter()
    _JOB.update(renderers=renderers, poses=drive.cam_to_map, sides=sides, png=p.png_compression, depth=depth)
    try:
        for i, res in enumerate(_frames(n, workers)):
            for s, img, dep, tr, tw in res:
                (seq_dir / f"image_{s}" / f"{i:06d}.png").write_bytes(img)
                if dep is not None:
                    (seq_dir / "depth_2" / f"{i:06d}.png").write_bytes(dep)
                t_render += tr
                t_write += tw
    finally:
        _JOB.clear()
    t_frames = time.perf_counter() - t_frames
    write_calib(seq_dir / "calib.txt", calibration(H, W))
    times = drive.times
    write_times(seq_dir / "times.txt", times)
    stamps_text = (seq_dir / "times.txt").read_text(encoding="utf-8").split()
    gt = kitti_poses(drive.cam_to_map)
    pose_file = (root / "poses" if plan.name in GROUND_TRUTH else root / "diagnostics" / "poses") / f"{plan.name}.txt"
    write_trajectory(pose_file, Trajectory(gt), "kitti")
    bad = plan.name in p.orbslam2.bad_sequences
    maps = simulate_orbslam(gt, times, rng_slam, p.orbslam2, bad=bad)
    write_keyframe_trajectory(root / "orbslam2" / plan.name / "KeyFrameTrajectory.txt", maps, stamps_text)
    entry = {
        "character": plan.character,
        "frames": n,
        "path_length_m": round(drive.path_length, 3),
        "duration_s": round(float(times[-1]), 3),
        "mean_speed_mps": round(float(np.mean(drive.speed)), 3),
        "max_speed_mps": round(float(np.max(drive.speed)), 3),
        "stopped_frames": int(np.sum(drive.speed < 0.05)),
        "max_yaw_rate_dps": round(float(np.degrees(np.max(np.abs(drive.yaw_rate)))), 3),
        "ground_truth": str(pose_file.relative_to(root)),
        "ground_plane": [round(v, 12) for v in _ground_plane(drive.cam_to_map[0])],
        "objects": {"boxes": scene.num_boxes, "cylinders": scene.num_cylinders},
        "orbslam2": {"simulated": True, "bad": bad, "maps": len(maps),
                     "keyframes": int(sum(len(m.frames) for m in maps)),
                     "first_frame": int(maps[0].frames[0]) if maps else None,
                     "map_scales": [round(m.scale, 6) for m in maps]},
    }
    timing = {"world_s": t_world, "render_s": t_render, "write_s": t_write, "frames": n * len(sides),
              "frames_s": t_frames, "workers": workers, "total_s": time.perf_counter() - t0}
    if progress is not None:
        progress(f"{plan.name} {plan.character:<11s} {n:5d} frames {drive.path_length:7.1f} m  "
                 f"{len(maps)} map(s) {entry['orbslam2']['keyframes']} keyframes  "
                 f"render {n * len(sides) / max(t_render, 1e-9):6.1f} frames/s a process, "
                 f"{n * len(sides) / max(t_frames, 1e-9):6.1f} frames/s written ({workers} processes)  "
                 f"({timing['total_s']:.1f} s)")
    return entry, timing


def render_benchmark(p: SynthesizeParams, seed: int, out: str | Path | None = None,
                     progress: Callable[[str], None] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Write the whole benchmark to ``out`` (default ``p.out``) atomically. Returns (manifest, timings)."""
    out = Path(out if out is not None else p.out)
    plans = sequence_plans(p)
    timings: dict[str, Any] = {"sequences": {}}
    t0 = time.perf_counter()
    with atomic_dir(out) as tmp:
        for d in ("sequences", "poses", "orbslam2"):
            (tmp / d).mkdir(parents=True, exist_ok=True)
        entries = {}
        for plan in plans:
            entries[plan.name], timings["sequences"][plan.name] = write_sequence(tmp, plan, p, seed, progress)
        params = to_dict(p)
        for key in ("out", "preview", "workers"):        # where and how fast, not what
            params.pop(key, None)
        manifest = {
            "generator": "motionhint.synthetic (procedural world, analytic ray casting, simulated ORB-SLAM2)",
            "seed": int(seed),
            "params": params,
            "image_size": [p.height, p.width],
            "cameras": [2, 3] if p.stereo else [2],
            "rate_hz": RATE_HZ,
            "depth": {"folder": "depth_2", "units": "millimetres", "invalid": 0, "max_m": 65.535,
                      "sequences": sorted(s for s in entries if writes_depth(p, s))} if p.depth else None,
            "ground_truth_sequences": sorted(s for s in entries if s in GROUND_TRUTH),
            "diagnostic_sequences": sorted(s for s in entries if s not in GROUND_TRUTH),
            "frames_total": int(sum(e["frames"] for e in entries.values())),
            "sequences": entries,
        }
        write_json(tmp / "manifest.json", manifest)
    total_frames = sum(t["frames"] for t in timings["sequences"].values())
    render_s = sum(t["render_s"] for t in timings["sequences"].values())
    timings.update({"total_s": time.perf_counter() - t0, "frames": total_frames,
                    "render_fps": total_frames / max(render_s, 1e-9),
                    "fps": total_frames / max(time.perf_counter() - t0, 1e-9)})
    return manifest, timings


# ---------------------------------------------------------------------------------------------------------------
# preview
# ---------------------------------------------------------------------------------------------------------------

def write_preview(root: str | Path, path: str | Path, samples: int = 6) -> None:
    """Sample frames with their depth, and a bird's-eye map of every trajectory (x-z), as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from motionhint.kitti import KittiOdometry
    from motionhint.trajectory import read_trajectory

    root = Path(root)
    ds = KittiOdometry(root)
    names = ds.sequences()
    # the sequences with depth maps first (they may be few: synthesize.depth_sequences), then evenly spaced others
    with_depth = [n for n in names if (root / "sequences" / n / "depth_2").is_dir()][:samples]
    others = [n for n in names if n not in with_depth]
    k = min(samples - len(with_depth), len(others))
    pick = with_depth + [others[int(round(i))] for i in np.linspace(0, len(others) - 1, k)] if k > 0 else with_depth
    pick = list(dict.fromkeys(pick))
    ncols = 6
    nrows_traj = math.ceil(len(names) / ncols)
    fig = plt.figure(figsize=(15, 2.0 * len(pick) / 2 + 2.3 * nrows_traj + 0.5))
    # a fixed layout: matplotlib's tight_layout measured every one of the ~70 axes' text (3-4 s of a smoke run)
    gs = fig.add_gridspec(math.ceil(len(pick) / 2) + nrows_traj, 4,
                          height_ratios=[1.0] * math.ceil(len(pick) / 2) + [2.2] * nrows_traj,
                          left=0.03, right=0.99, bottom=0.03, top=0.95, hspace=0.35, wspace=0.08)
    for k, name in enumerate(pick):
        seq = ds.sequence(name)
        i = seq.num_frames // 2
        r, c = divmod(k, 2)
        ax = fig.add_subplot(gs[r, 2 * c])
        ax.imshow(seq.load_image(i))
        ax.set_title(f"{name} frame {i}", fontsize=8)
        ax.axis("off")
        ax = fig.add_subplot(gs[r, 2 * c + 1])
        d = seq.load_depth(i)
        if d is not None:
            ax.imshow(np.where(d > 0, 1.0 / np.maximum(d, 1e-3), np.nan), cmap="magma")
            ax.set_title("inverse depth (black: none)", fontsize=8)
        ax.set_facecolor("black")
        ax.set_xticks([])
        ax.set_yticks([])
    base = math.ceil(len(pick) / 2)
    inner = gs[base:, :].subgridspec(nrows_traj, ncols, hspace=0.45, wspace=0.35)
    for k, name in enumerate(names):
        p = root / "poses" / f"{name}.txt"
        if not p.is_file():
            p = root / "diagnostics" / "poses" / f"{name}.txt"
        if not p.is_file():
            continue
        t = read_trajectory(p, "kitti").poses[:, :3, 3]
        r, c = divmod(k, ncols)
        ax = fig.add_subplot(inner[r, c])
        ax.plot(t[:, 0], t[:, 2], lw=1.0)
        ax.plot(t[:1, 0], t[:1, 2], "o", ms=3, color="green")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{name} ({'gt' if name in GROUND_TRUTH else 'diagnostics'})", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.suptitle("Synthetic benchmark: sample frames, depth and bird's-eye trajectories (x right, z forward; m)",
                 fontsize=10)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=72, format="png")
    plt.close(fig)


__all__ = ["KITTI_SEQUENCES", "GROUND_TRUTH", "SequencePlan", "intrinsics", "calibration", "camera_offset",
           "sequence_plans", "plan_sequence", "write_sequence", "render_benchmark", "write_preview", "depth_png"]
