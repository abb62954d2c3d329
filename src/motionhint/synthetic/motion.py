"""Vehicle motion: a speed profile along the planned route and a kinematic bicycle model that follows it.

The controller is a pure-pursuit steering law on the planned lane path plus a speed controller that
tracks a profile limited by the road's speed, the lateral acceleration in curves, acceleration and
braking limits, the slow-downs and stops at junctions. The driver is not a perfect controller: a
correlated error on the throttle/brake command and on the steering angle makes the speed and the yaw
rate fluctuate as a human driver's do. The body's pitch and roll follow the longitudinal and lateral
accelerations through a damped spring (the suspension) and the road surface under the wheels: a random
profile *along the road* (pitch, roll and heave as functions of the distance driven, so a standing
vehicle stands still and a fast one shakes faster); the camera sits ``camera_height`` above the road
looking forward. All of it is the vehicle's motion: the poses are exact, no noise is added to them.

Frames: the map frame is X east, Y north, Z up; the body frame x forward, y left, z up; the camera frame
is KITTI's (x right, y down, z forward). Poses are camera-to-map 4x4 matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from motionhint.synthetic.layout import Layout

# camera axes expressed in the body frame (columns: camera x, y, z)
R_BODY_CAM = np.array([[0.0, 0.0, 1.0],
                       [-1.0, 0.0, 0.0],
                       [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class VehicleParams:
    """The vehicle, its controller and its suspension (``synthesize.vehicle`` in params.yaml)."""

    wheelbase: float = 2.7
    max_steer_deg: float = 33.0
    steer_rate_deg: float = 45.0          # steering-wheel speed limit (road-wheel angle per second)
    accel: float = 2.5                    # m/s^2
    brake: float = 3.5                    # m/s^2
    lat_accel: float = 2.2                # m/s^2 allowed in curves
    max_speed: float = 31.0               # m/s (the road's speed and the traffic set the speed below it)
    camera_height: float = 1.65           # m above the road
    camera_forward: float = 1.5           # m ahead of the rear axle
    pitch_per_accel_deg: float = 0.35     # nose-down pitch per m/s^2 of deceleration
    roll_per_lat_accel_deg: float = 0.45  # outward roll per m/s^2 of lateral acceleration
    suspension_hz: float = 1.3
    suspension_damping: float = 0.55
    roughness_deg: float = 0.06           # std of the road-surface pitch felt by the body
    roll_roughness_deg: float = 0.08      # std of the road-surface roll (cross slope, uneven wheel tracks)
    roughness_length_m: float = 2.5       # correlation length of the road surface along the road, m
    heave_m: float = 0.002                # std of the road-surface vertical motion
    bump_spacing_m: float = 30.0          # mean distance between road bumps (joints, manholes, potholes), m
    bump_height_m: float = 0.02           # std of a bump's height (negative: a pothole), m
    track_m: float = 1.6                  # distance between the left and right wheels, m
    accel_noise: float = 0.8              # std of the driver's throttle/brake error, m/s^2
    accel_noise_s: float = 0.6            # its correlation time, s
    steer_noise_deg: float = 0.4          # std of the driver's steering error (road-wheel angle), deg
    steer_noise_s: float = 0.6            # its correlation time, s
    speed_gain: float = 2.0               # 1/s: acceleration command per m/s of speed error

    def validate(self, where: str) -> None:
        from motionhint.config import require

        for name in ("wheelbase", "max_steer_deg", "steer_rate_deg", "accel", "brake", "lat_accel", "max_speed",
                     "camera_height", "suspension_hz", "suspension_damping", "speed_gain"):
            require(getattr(self, name) > 0, f"{where}.{name}", f"must be > 0, got {getattr(self, name)}")
        for name in ("roughness_length_m", "accel_noise_s", "steer_noise_s", "bump_spacing_m", "track_m"):
            require(getattr(self, name) > 0, f"{where}.{name}", f"must be > 0, got {getattr(self, name)}")
        for name in ("pitch_per_accel_deg", "roll_per_lat_accel_deg", "roughness_deg", "heave_m", "accel_noise",
                     "steer_noise_deg", "bump_height_m", "roll_roughness_deg"):
            require(getattr(self, name) >= 0, f"{where}.{name}", f"must be >= 0, got {getattr(self, name)}")
        require(self.max_speed <= 40.0, f"{where}.max_speed", f"must be <= 40 m/s, got {self.max_speed}")


@dataclass
class Drive:
    """The simulated drive, one entry per frame."""

    times: np.ndarray          # [N] seconds
    cam_to_map: np.ndarray     # [N, 4, 4] camera (cam0) poses in the map frame
    position: np.ndarray       # [N, 2] rear-axle position
    heading: np.ndarray        # [N] rad
    speed: np.ndarray          # [N] m/s
    accel: np.ndarray          # [N] m/s^2 (longitudinal)
    yaw_rate: np.ndarray       # [N] rad/s
    pitch: np.ndarray          # [N] rad (nose down positive)
    roll: np.ndarray           # [N] rad (right side down positive)
    route_progress: float      # arc length of the planned route reached, m

    def __len__(self) -> int:
        return int(len(self.times))

    @property
    def path_length(self) -> float:
        c = self.cam_to_map[:, :3, 3]
        return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))


def route_curvature(route: np.ndarray, s: np.ndarray, window: float = 3.0) -> np.ndarray:
    """Signed curvature ``[M]`` of a dense polyline, smoothed over ``window`` metres."""
    d = np.diff(route, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    h = np.concatenate([h, h[-1:]])
    ds = float(np.median(np.diff(s))) if len(s) > 1 else 1.0
    k = max(1, int(round(window / max(ds, 1e-6))))
    hp = np.concatenate([np.full(k, h[0]), h, np.full(k, h[-1])])
    dh = (hp[2 * k:] - hp[:-2 * k]) / (2 * k * ds)
    return dh


def speed_profile(s: np.ndarray, limit: np.ndarray, curvature: np.ndarray, vp: VehicleParams,
                  v0: float) -> np.ndarray:
    """The fastest speed along ``s`` within the limits, curve speeds, acceleration and braking (no stops)."""
    v = np.minimum(np.minimum(limit, vp.max_speed), np.sqrt(vp.lat_accel / np.maximum(np.abs(curvature), 1e-6)))
    ds = np.diff(s)
    out = v.copy()
    out[0] = min(out[0], v0) if v0 > 0 else out[0]
    # backward pass (braking), then forward pass (acceleration) from the initial speed
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(out[i], math.sqrt(out[i + 1] ** 2 + 2.0 * 0.8 * vp.brake * ds[i]))
    fwd = out.copy()
    fwd[0] = min(out[0], max(v0, 0.0)) if v0 >= 0 else out[0]
    for i in range(1, len(fwd)):
        fwd[i] = min(out[i], math.sqrt(fwd[i - 1] ** 2 + 2.0 * 0.8 * vp.accel * ds[i - 1]))
    return fwd


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def camera_pose(x: float, y: float, heading: float, pitch: float, roll: float, heave: float,
                vp: VehicleParams) -> np.ndarray:
    """Camera-to-map 4x4 pose of a vehicle at rear-axle ``(x, y)`` with the given attitude."""
    Rb = _rot_z(heading) @ _rot_y(pitch) @ _rot_x(roll)
    T = np.eye(4)
    T[:3, :3] = Rb @ R_BODY_CAM
    T[:3, 3] = np.array([x, y, heave]) + Rb @ np.array([vp.camera_forward, 0.0, vp.camera_height])
    return T


def _ar1(rng: np.random.Generator, n: int, sigma: float, corr_steps: float) -> np.ndarray:
    """A stationary first-order autoregressive sequence of ``n`` samples, std ``sigma``, correlation
    ``exp(-1 / corr_steps)`` between neighbours."""
    from scipy.signal import lfilter

    a = math.exp(-1.0 / max(corr_steps, 1e-6))
    e = rng.standard_normal(n) * sigma * math.sqrt(1.0 - a * a)
    x0 = rng.standard_normal() * sigma
    out, _ = lfilter([1.0], [1.0, -a], e, zi=[a * x0])
    return out


ROAD_STEP = 0.05    # m: the sampling of the road-surface profile along the distance driven


def _road_surface(rng: np.random.Generator, length: float, vp: VehicleParams) -> np.ndarray:
    """The road surface under the vehicle ``[M, 3]`` (pitch rad, roll rad, heave m) every ``ROAD_STEP``
    metres driven: each the sum of a smooth undulation (``roughness_length_m``) and a 4x shorter texture
    (a third of the variance), so that the profile has the broad spectrum of a real road; plus discrete
    bumps (joints, manholes, potholes) under the left, the right or both wheel tracks, which the front
    and then the rear axle drive over (pitch ``(z_front - z_rear) / wheelbase``, roll
    ``(z_left - z_right) / track``, heave their mean)."""
    n = int(math.ceil(length / ROAD_STEP)) + 2
    corr = vp.roughness_length_m / ROAD_STEP
    out = np.empty((n, 3))
    for k, sigma in enumerate((math.radians(vp.roughness_deg), math.radians(vp.roll_roughness_deg), vp.heave_m)):
        out[:, k] = (_ar1(rng, n, sigma * math.sqrt(2.0 / 3.0), corr)
                     + _ar1(rng, n, sigma * math.sqrt(1.0 / 3.0), 0.25 * corr))
    # bumps: elevation of the left and right wheel tracks at distance s (rear axle at s, front at s + L)
    lag = int(round(vp.wheelbase / ROAD_STEP))
    zl = np.zeros(n + lag)
    zr = np.zeros(n + lag)
    s = float(rng.exponential(vp.bump_spacing_m))
    while s < (n + lag) * ROAD_STEP:
        width = float(rng.uniform(0.4, 2.5))
        h = float(rng.normal(0.0, vp.bump_height_m))
        side = rng.random()
        a = int(s / ROAD_STEP)
        m = max(2, int(width / ROAD_STEP))
        shape = h * 0.5 * (1.0 - np.cos(2.0 * math.pi * np.arange(m) / (m - 1)))
        b = min(a + m, n + lag)
        if side < 0.7 or side >= 0.85:
            zl[a:b] += shape[:b - a]
        if side >= 0.7:
            zr[a:b] += shape[:b - a]
        s += width + float(rng.exponential(vp.bump_spacing_m))
    zm = 0.5 * (zl + zr)
    out[:, 0] -= (zm[lag:lag + n] - zm[:n]) / vp.wheelbase      # front up: nose up (pitch is nose-down positive)
    out[:, 1] += 0.5 * ((zr[:n] - zl[:n]) + (zr[lag:lag + n] - zl[lag:lag + n])) / vp.track_m   # right down +
    out[:, 2] += 0.5 * (zm[:n] + zm[lag:lag + n])
    return out


def _road_at(road: np.ndarray, driven: float) -> tuple[float, float, float]:
    f = driven / ROAD_STEP
    i = min(int(f), len(road) - 2)
    w = min(f - i, 1.0)
    a, b = road[i], road[i + 1]
    return (float(a[0] + w * (b[0] - a[0])), float(a[1] + w * (b[1] - a[1])), float(a[2] + w * (b[2] - a[2])))


def simulate_drive(layout: Layout, n_frames: int, vp: VehicleParams, rng: np.random.Generator, *,
                   rate_hz: float = 10.0, min_length: float = 0.0, max_frames: int | None = None,
                   substeps: int = 5) -> Drive:
    """Drive the planned route for ``n_frames`` frames (more, up to ``max_frames``, until the camera has
    travelled ``min_length`` metres). Raises ValueError when the route is too short for the request."""
    route = layout.route
    s_route = layout.route_s
    curv = route_curvature(route, s_route)
    base = speed_profile(s_route, layout.route_speed, curv, vp, layout.initial_speed)
    stops = sorted(layout.stops)
    slows = sorted(layout.slowdowns)
    dt = 1.0 / (rate_hz * substeps)
    L = vp.wheelbase
    max_steer = math.radians(vp.max_steer_deg)
    steer_rate = math.radians(vp.steer_rate_deg)
    limit_frames = max(n_frames, max_frames or n_frames)

    # initial state: on the route, aligned with it
    h0 = math.atan2(route[min(8, len(route) - 1), 1] - route[0, 1], route[min(8, len(route) - 1), 0] - route[0, 0])
    x, y, psi = float(route[0, 0]), float(route[0, 1]), h0
    v = float(layout.initial_speed)
    delta, a_f = 0.0, 0.0
    idx = 0
    stop_k, waiting = 0, -1.0
    # suspension states
    w = 2.0 * math.pi * vp.suspension_hz
    z = vp.suspension_damping
    pitch = pitch_d = roll = roll_d = 0.0
    n_steps = limit_frames * substeps + 1
    road = _road_surface(rng, float(s_route[-1]) + 50.0, vp)
    # the driver's errors: on the acceleration command and on the steering angle (time-correlated)
    acc_err = _ar1(rng, n_steps, vp.accel_noise, vp.accel_noise_s * rate_hz * substeps)
    steer_err = _ar1(rng, n_steps, math.radians(vp.steer_noise_deg), vp.steer_noise_s * rate_hz * substeps)
    driven = 0.0               # distance driven by the rear axle, m (indexes the road surface)

    rec = {k: [] for k in ("x", "y", "psi", "v", "a", "yaw", "pitch", "roll", "heave")}
    step = 0
    travelled = 0.0
    frame = 0
    last_c = None
    while True:
        if step % substeps == 0:
            rec["x"].append(x); rec["y"].append(y); rec["psi"].append(psi); rec["v"].append(v)
            rec["a"].append(a_f); rec["yaw"].append(v * math.tan(delta) / L)
            rp, rr, rh = _road_at(road, driven)
            p_tot, r_tot = pitch + rp, roll + rr
            rec["pitch"].append(p_tot); rec["roll"].append(r_tot); rec["heave"].append(rh)
            c = camera_pose(x, y, psi, p_tot, r_tot, rh, vp)[:3, 3]
            if last_c is not None:
                travelled += float(np.linalg.norm(c - last_c))
            last_c = c
            frame += 1
            if frame >= n_frames and (travelled >= min_length or frame >= limit_frames):
                break
        # progress along the route (local search ahead)
        hi = min(len(route), idx + 200)
        d2 = (route[idx:hi, 0] - x) ** 2 + (route[idx:hi, 1] - y) ** 2
        idx = idx + int(np.argmin(d2))
        if idx >= len(route) - 40:
            raise ValueError(f"the planned route ({s_route[-1]:.0f} m) is too short for {n_frames} frames")
        s_now = s_route[idx]
        # speed reference: the profile a little ahead, and the next stop
        look = s_now + max(v * 0.6, 1.0)
        j = min(int(np.searchsorted(s_route, look)), len(route) - 1)
        v_ref = float(base[j])
        for s_slow, v_slow in slows:         # slow-downs at junctions (yield, look): brake for them in time
            gap = s_slow - s_now
            if -6.0 < gap < 60.0:
                v_ref = min(v_ref, math.sqrt(v_slow * v_slow + 2.0 * 0.6 * vp.brake * max(gap, 0.0)))
        if stop_k < len(stops):
            s_stop, wait = stops[stop_k]
            gap = s_stop - s_now
            if waiting >= 0.0:
                v_ref = 0.0
                waiting += dt
                if waiting >= wait:
                    stop_k += 1
                    waiting = -1.0
            elif gap < 1.5 and v < 1.5:
                waiting = 0.0
                v_ref = 0.0
            elif gap < -2.0:        # passed it (should not happen): forget it
                stop_k += 1
            else:
                v_ref = min(v_ref, math.sqrt(2.0 * 0.7 * vp.brake * max(gap - 0.5, 0.0)))
        a_cmd = float(np.clip(vp.speed_gain * (v_ref - v) + (acc_err[step] if v > 0.5 else 0.0), -vp.brake, vp.accel))
        if waiting >= 0.0:
            a_cmd = -0.8 * vp.brake if v > 0 else 0.0
        a_f += (a_cmd - a_f) * min(1.0, dt / 0.35)      # actuator lag (smooth jerk)
        # pure pursuit on the lane path
        ld = float(np.clip(3.0 + 0.7 * v, 4.5, 16.0))
        jt = min(int(np.searchsorted(s_route, s_now + ld)), len(route) - 1)
        tx, ty = route[jt, 0] - x, route[jt, 1] - y
        alpha = math.atan2(ty, tx) - psi
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        dist = max(math.hypot(tx, ty), 1e-3)
        d_cmd = math.atan2(2.0 * L * math.sin(alpha), dist) + steer_err[step]
        d_cmd = float(np.clip(d_cmd, -max_steer, max_steer))
        delta += float(np.clip(d_cmd - delta, -steer_rate * dt, steer_rate * dt))
        # integrate the kinematic bicycle model (rear-axle reference)
        v_new = max(v + a_f * dt, 0.0)
        if v_new == 0.0 and a_f < 0:
            a_f = 0.0
        vm = 0.5 * (v + v_new)
        psi_mid = psi + 0.5 * vm * math.tan(delta) / L * dt
        x += vm * math.cos(psi_mid) * dt
        y += vm * math.sin(psi_mid) * dt
        psi += vm * math.tan(delta) / L * dt
        driven += vm * dt
        v = v_new
        # suspension: pitch follows deceleration, roll the lateral acceleration
        a_lat = v * v * math.tan(delta) / L
        p_tgt = -math.radians(vp.pitch_per_accel_deg) * a_f
        r_tgt = math.radians(vp.roll_per_lat_accel_deg) * a_lat
        pitch_dd = w * w * (p_tgt - pitch) - 2.0 * z * w * pitch_d
        roll_dd = w * w * (r_tgt - roll) - 2.0 * z * w * roll_d
        pitch_d += pitch_dd * dt
        roll_d += roll_dd * dt
        pitch += pitch_d * dt
        roll += roll_d * dt
        step += 1

    n = len(rec["x"])
    times = np.arange(n) / rate_hz
    poses = np.stack([camera_pose(rec["x"][i], rec["y"][i], rec["psi"][i], rec["pitch"][i], rec["roll"][i],
                                  rec["heave"][i], vp) for i in range(n)])
    return Drive(times=times, cam_to_map=poses, position=np.stack([rec["x"], rec["y"]], axis=1),
                 heading=np.array(rec["psi"]), speed=np.array(rec["v"]), accel=np.array(rec["a"]),
                 yaw_rate=np.array(rec["yaw"]), pitch=np.array(rec["pitch"]), roll=np.array(rec["roll"]),
                 route_progress=float(s_route[idx]))


def kitti_poses(cam_to_map: np.ndarray) -> np.ndarray:
    """Poses relative to the first camera (``G_k = inv(C_0) C_k``): KITTI's ground-truth convention."""
    C0inv = np.linalg.inv(cam_to_map[0])
    return np.einsum("ij,njk->nik", C0inv, cam_to_map)


__all__ = ["VehicleParams", "Drive", "simulate_drive", "speed_profile", "route_curvature", "camera_pose",
           "kitti_poses", "R_BODY_CAM"]
