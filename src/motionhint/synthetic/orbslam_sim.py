"""A *simulated* monocular ORB-SLAM2 run: its ``KeyFrameTrajectory.txt`` from the ground truth and an error model.

This is not ORB-SLAM2: no image is looked at. It reproduces what the import stage has to cope with in
the files the real system writes with ``SaveKeyFrameTrajectoryTUM`` on KITTI:

- keyframes only: one every few frames (``keyframe_gap``), one every ``turn_gap`` frames while the
  camera turns faster than ``turn_rate_deg``, none while it stands still;
- late initialisation: the first keyframe is some frames after the start (``init_frames``, at most a
  fifth of the sequence);
- the world frame is the first keyframe of a map, the scale arbitrary per map (``scale_range``: map
  units per metre, monocular ORB-SLAM2 normalises the initial map to median depth 1);
- slow drift: the log-scale and the rotation follow random walks over the distance travelled
  (``scale_drift``, ``rot_drift_deg``) plus a constant scale and rotation drift rate per map
  (``scale_trend_per_100m``, ``rot_bias_deg_per_100m``);
- pose noise on every keyframe (``trans_noise`` relative to the keyframe step, ``rot_noise_deg``);
- occasional tracking loss (``loss_per_1000_frames``): a gap of ``loss_gap`` frames without keyframes,
  then a new map with a new world frame and a new scale;
- the sequences in ``bad_sequences`` get ``bad_factor`` times the drift and more losses, like the KITTI
  runs that the MotionHint authors dropped (01, 08, 14 and 21).

Each line is ``timestamp tx ty tz qx qy qz qw``: camera-to-world, the timestamp as ORB-SLAM2 prints the
value it read from ``times.txt`` (fixed, 6 decimals), the rest float32 values with 7 decimals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from motionhint import geometry


@dataclass(frozen=True)
class OrbSlamParams:
    """The error model of the simulated monocular ORB-SLAM2 (``synthesize.orbslam2`` in params.yaml)."""

    init_frames: tuple[int, int] = (6, 30)
    keyframe_gap: tuple[int, int] = (2, 5)
    turn_gap: int = 1
    turn_rate_deg: float = 8.0
    min_motion_m: float = 0.2
    scale_range: tuple[float, float] = (0.03, 0.3)
    scale_drift: float = 0.004
    scale_trend_per_100m: float = 0.015
    rot_drift_deg: float = 0.006
    rot_bias_deg_per_100m: float = 0.35
    trans_noise: float = 0.02
    rot_noise_deg: float = 0.03
    loss_per_1000_frames: float = 0.5
    loss_gap: tuple[int, int] = (10, 40)
    bad_sequences: list[str] = field(default_factory=lambda: ["01", "08", "14", "21"])
    bad_factor: float = 10.0

    def validate(self, where: str) -> None:
        from motionhint.config import require

        for name in ("init_frames", "keyframe_gap", "loss_gap"):
            lo, hi = getattr(self, name)
            require(0 <= lo <= hi, f"{where}.{name}", f"must be [low, high] with 0 <= low <= high, got {[lo, hi]}")
        require(self.keyframe_gap[0] >= 1, f"{where}.keyframe_gap", "keyframes need a gap of at least 1 frame")
        require(self.turn_gap >= 1, f"{where}.turn_gap", f"must be >= 1, got {self.turn_gap}")
        lo, hi = self.scale_range
        require(0 < lo <= hi, f"{where}.scale_range", f"must be [low, high] with 0 < low <= high, got {[lo, hi]}")
        for name in ("turn_rate_deg", "min_motion_m", "scale_drift", "scale_trend_per_100m", "rot_drift_deg",
                     "rot_bias_deg_per_100m",
                     "trans_noise", "rot_noise_deg", "loss_per_1000_frames"):
            require(getattr(self, name) >= 0, f"{where}.{name}", f"must be >= 0, got {getattr(self, name)}")
        require(self.bad_factor >= 1, f"{where}.bad_factor", f"must be >= 1, got {self.bad_factor}")
        for s in self.bad_sequences:
            require(len(s) == 2 and s.isdigit(), f"{where}.bad_sequences", f"expected names like '01', got {s!r}")


@dataclass
class SlamMap:
    """One map of the simulated run: keyframe indices and their poses in the map's world frame."""

    frames: np.ndarray      # [K] frame indices (increasing)
    poses: np.ndarray       # [K, 4, 4] camera-to-world, world = the map's first keyframe
    scale: float            # map units per metre at the map's start


def _so3_exp(w: np.ndarray) -> np.ndarray:
    return geometry.axis_angle_to_matrix(np.asarray(w, dtype=np.float64))


def simulate_orbslam(gt: np.ndarray, times: np.ndarray, rng: np.random.Generator, params: OrbSlamParams,
                     bad: bool = False) -> list[SlamMap]:
    """Keyframe maps of a simulated monocular run over the ground truth ``gt [N, 4, 4]`` (camera-to-world)."""
    n = len(gt)
    k = params.bad_factor if bad else 1.0
    loss_p = params.loss_per_1000_frames * (3.0 if bad else 1.0) / 1000.0
    centres = gt[:, :3, 3]
    dt = np.diff(times) if n > 1 else np.array([0.1])
    rel = np.einsum("nji,njk->nik", gt[:-1, :3, :3], gt[1:, :3, :3]) if n > 1 else np.zeros((0, 3, 3))
    yaw_rate = np.degrees(geometry.rotation_angle(rel)) / np.maximum(dt, 1e-6) if n > 1 else np.zeros(0)
    maps: list[SlamMap] = []
    # initialisation takes some frames, but never more than a fifth of a (short) sequence
    f = min(int(rng.integers(params.init_frames[0], params.init_frames[1] + 1)), max(1, n // 5))
    while f < n - 2:
        # keyframes of one map, until the end or a tracking loss
        kfs = [f]
        last = f
        gap = int(rng.integers(params.keyframe_gap[0], params.keyframe_gap[1] + 1))
        lost_at = None
        j = f + 1
        while j < n:
            if rng.random() < loss_p and len(kfs) >= 3:
                lost_at = j
                break
            turning = yaw_rate[j - 1] > params.turn_rate_deg if j - 1 < len(yaw_rate) else False
            want = params.turn_gap if turning else gap
            moved = np.linalg.norm(centres[j] - centres[last])
            rot = np.degrees(geometry.rotation_angle(gt[last, :3, :3].T @ gt[j, :3, :3]))
            if j - last >= want and (moved >= params.min_motion_m or rot >= 2.0):
                kfs.append(j)
                last = j
                gap = int(rng.integers(params.keyframe_gap[0], params.keyframe_gap[1] + 1))
            j += 1
        if len(kfs) >= 2:
            maps.append(_map_poses(gt, np.array(kfs), rng, params, k))
        if lost_at is None:
            break
        f = lost_at + int(rng.integers(params.loss_gap[0], params.loss_gap[1] + 1))
    return maps


def _map_poses(gt: np.ndarray, kfs: np.ndarray, rng: np.random.Generator, params: OrbSlamParams,
               k: float) -> SlamMap:
    lo, hi = params.scale_range
    scale0 = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    log_s = math.log(scale0)
    bias = np.radians(rng.standard_normal(3) * params.rot_bias_deg_per_100m * k) / 100.0   # rad per metre
    trend = float(rng.standard_normal()) * params.scale_trend_per_100m * k / 100.0          # log-scale per metre
    E = np.eye(4)
    poses = [E.copy()]
    for a, b in zip(kfs[:-1], kfs[1:]):
        r = np.linalg.inv(gt[a]) @ gt[b]
        step = float(np.linalg.norm(r[:3, 3]))
        log_s += trend * step + rng.standard_normal() * params.scale_drift * k * math.sqrt(step)
        drift = bias * step + np.radians(rng.standard_normal(3) * params.rot_drift_deg * k * math.sqrt(step))
        est = np.eye(4)
        est[:3, :3] = _so3_exp(drift) @ r[:3, :3]
        est[:3, 3] = math.exp(log_s) * r[:3, 3]
        E = E @ est
        poses.append(E.copy())
    poses = np.stack(poses)
    # per-keyframe noise (not accumulated): the local bundle adjustment's jitter
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    mean_step = float(np.mean(steps)) if len(steps) else 0.0
    noisy = poses.copy()
    for i in range(1, len(poses)):
        N = np.eye(4)
        N[:3, :3] = _so3_exp(np.radians(rng.standard_normal(3) * params.rot_noise_deg))
        noisy[i, :3, :3] = poses[i, :3, :3] @ N[:3, :3]
        noisy[i, :3, 3] = poses[i, :3, 3] + rng.standard_normal(3) * params.trans_noise * mean_step
    return SlamMap(frames=kfs.copy(), poses=noisy, scale=scale0)


def format_keyframe_trajectory(maps: list[SlamMap], stamps_text: list[str]) -> str:
    """The text of ``KeyFrameTrajectory.txt`` (keyframes in creation order, maps one after the other)."""
    lines = []
    for m in maps:
        q = geometry.matrix_to_quat(m.poses[:, :3, :3])
        t = m.poses[:, :3, 3]
        for i, f in enumerate(m.frames.tolist()):
            stamp = float(stamps_text[f])
            vals = [float(np.float32(x)) for x in (*t[i], *q[i])]
            lines.append(f"{stamp:.6f} " + " ".join(f"{v:.7f}" for v in vals))
    return "\n".join(lines) + ("\n" if lines else "")


def write_keyframe_trajectory(path: str | Path, maps: list[SlamMap], stamps_text: list[str]) -> None:
    from motionhint.fileio import atomic_open

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(format_keyframe_trajectory(maps, stamps_text))


__all__ = ["OrbSlamParams", "SlamMap", "simulate_orbslam", "format_keyframe_trajectory",
           "write_keyframe_trajectory"]
