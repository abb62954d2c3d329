"""Keyframe trajectories -> per-frame, segmented trajectories (pure logic, no I/O): :func:`import_poses`.

* **association** of timestamps with the frames of a sequence (nearest ``times.txt`` entry within a
  tolerance, :func:`associate_stamps`), or of KITTI line order / KITTI frame indices with frames;
* **segmentation** of the keyframes into pieces that one map observed with one scale
  (:func:`find_breaks`): a split where consecutive keyframes are too many frames apart (a tracking gap),
  where one step, as a vector in the camera's axes, is unlike the motion on both its sides (the jump to the
  origin of a new map), where consecutive keyframes rotate faster than a vehicle turns, and where the step
  length changes abruptly, lastingly and coherently by a large factor (a new map with a new scale; braking
  and stand-stills change it gradually or into jitter). The thresholds are calibrated on the real KITTI
  drives (tests/test_importer.py): their largest jump score is 2.8 and rotation 4.8 deg/frame;
* **interpolation** of keyframes onto every frame inside a segment (:func:`interpolate_segment`: translation
  linear, rotation slerp, parametrised by the frame times), never beyond the first or last keyframe.

Poses are 4x4 float64 camera-to-world matrices (docs/architecture.md); frame indices are int64.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from motionhint.geometry import axis_angle_to_matrix, matrix_to_axis_angle, rotation_angle
from motionhint.importer.params import ImportParams

__all__ = ["Association", "Break", "ImportResult", "associate_stamps", "find_breaks", "import_poses",
           "interpolate_segment", "split_at_breaks", "step_features"]

# ----------------------------------------------------------------------------------------------------------
# association
# ----------------------------------------------------------------------------------------------------------

@dataclass
class Association:
    """Per timestamp: its frame (-1 where none is within the tolerance), distance to it, and range flags."""

    frames: np.ndarray          # [N] int64, -1 = unmatched
    residual_s: np.ndarray      # [N] float64, |stamp - times[frame]| (of the nearest frame)
    outside: np.ndarray         # [N] bool: before the first or after the last frame by more than the tolerance

    @property
    def matched(self) -> np.ndarray:
        return self.frames >= 0

    @property
    def n_unmatched(self) -> int:
        return int(np.count_nonzero(~self.matched & ~self.outside))


def associate_stamps(stamps: np.ndarray, frame_times: np.ndarray, tolerance_s: float) -> Association:
    """Match each timestamp to the nearest frame time (``times.txt``, increasing) within ``tolerance_s``."""
    stamps = np.asarray(stamps, dtype=np.float64)
    times = np.asarray(frame_times, dtype=np.float64)
    if times.ndim != 1 or len(times) == 0:
        raise ValueError("associate_stamps: frame_times must be a non-empty 1-D array")
    if len(times) > 1 and np.any(np.diff(times) <= 0):
        raise ValueError("associate_stamps: frame_times must be strictly increasing")
    right = np.clip(np.searchsorted(times, stamps), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    d_left = np.abs(stamps - times[left])
    d_right = np.abs(stamps - times[right])
    nearest = np.where(d_left <= d_right, left, right).astype(np.int64)
    residual = np.minimum(d_left, d_right)
    ok = residual <= tolerance_s
    outside = (stamps < times[0] - tolerance_s) | (stamps > times[-1] + tolerance_s)
    return Association(frames=np.where(ok, nearest, -1).astype(np.int64), residual_s=residual, outside=outside)


# ----------------------------------------------------------------------------------------------------------
# segmentation
# ----------------------------------------------------------------------------------------------------------

@dataclass
class Break:
    """A split between keyframe ``index`` and ``index + 1`` (positions in the sorted keyframe list)."""

    index: int
    after_frame: int
    before_frame: int
    kind: str            # "gap" | "jump" | "rotation" | "scale"
    value: float         # frames (gap), step / reference (jump), deg/frame (rotation), median ratio (scale)

    def as_dict(self) -> dict[str, Any]:
        v = float(self.value)
        return {"after_frame": self.after_frame, "before_frame": self.before_frame, "kind": self.kind,
                "value": round(v, 6) if math.isfinite(v) else None}


def _side_windows(x: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Windows of the up to ``w`` values just before and just after each position (NaN-padded, excluding it).

    ``x`` is ``[n]`` or ``[n, d]``; the windows are ``[n, w]`` or ``[n, d, w]``.
    """
    n = len(x)
    padw = [(w, w)] + [(0, 0)] * (x.ndim - 1)
    pad = np.pad(x.astype(np.float64), padw, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, w, axis=0)   # win[j] = pad[j : j + w]
    return win[0:n], win[w + 1:w + 1 + n]                              # x[i-w : i], x[i+1 : i+1+w]


def _nanmedian_last(a: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=RuntimeWarning)      # all-NaN windows give NaN
        return np.nanmedian(a, axis=-1)


def step_features(frames: np.ndarray, poses: np.ndarray, p: ImportParams) -> dict[str, np.ndarray]:
    """Per step ``i`` (keyframe i -> i+1) of one gap-free run: what the break tests look at.

    ``v``: step length per frame; ``u``: the step as a vector in camera i's axes, per frame; ``omega``: rotation
    per frame (degrees); ``mb`` / ``ma``: median step length of the ``window`` steps before / after (``nb`` /
    ``na`` of them exist); ``ub`` / ``ua``: component-wise median of ``u`` on each side; ``lb`` / ``la``: median
    step length of the ``10 x window`` steps on each side (the longer view).
    """
    df = np.diff(frames).astype(np.float64)
    d = np.diff(poses[:, :3, 3], axis=0)
    v = np.linalg.norm(d, axis=1) / df
    u = np.einsum("nji,nj->ni", poses[:-1, :3, :3], d) / df[:, None]
    rel = np.swapaxes(poses[:-1, :3, :3], -1, -2) @ poses[1:, :3, :3]
    omega = np.degrees(rotation_angle(rel)) / df
    b, a = _side_windows(v, p.window)
    ub_w, ua_w = _side_windows(u, p.window)
    lb_w, la_w = _side_windows(v, 10 * p.window)
    return {
        "v": v, "u": u, "omega": omega,
        "mb": _nanmedian_last(b), "ma": _nanmedian_last(a),
        "nb": np.count_nonzero(~np.isnan(b), axis=1), "na": np.count_nonzero(~np.isnan(a), axis=1),
        "ub": _nanmedian_last(ub_w), "ua": _nanmedian_last(ua_w),
        "lb": _nanmedian_last(lb_w), "la": _nanmedian_last(la_w),
    }


def _jump_scores(f: dict[str, np.ndarray], min_speed_fraction: float) -> np.ndarray:
    """How far each step is from the motion of both its sides: ``min_s |u_i - u_s| / max(|u_s|, floor)``.

    A step inside one map resembles its neighbours on at least one side (the motion of a vehicle changes
    smoothly); the step from the last keyframe of a map to the first of a new map, which starts at its own
    origin, points anywhere and has any length, so it resembles neither. ``floor`` (``min_speed_fraction`` x
    the larger of the two long-window medians) keeps the jitter of a vehicle at a stand-still from counting.
    """
    floor = min_speed_fraction * np.fmax(f["lb"], f["la"])
    scores = []
    for side in ("ub", "ua"):
        ref = f[side]
        den = np.fmax(np.linalg.norm(ref, axis=1), floor)
        with np.errstate(divide="ignore", invalid="ignore"):
            sc = np.linalg.norm(f["u"] - ref, axis=1) / den
        sc = np.where(den > 0, sc, np.where(np.linalg.norm(f["u"], axis=1) > 0, np.inf, 0.0))
        scores.append(np.where(np.isnan(ref[:, 0]), np.nan, sc))   # NaN: that side has no steps
    return np.fmin(scores[0], scores[1])                             # fmin: a missing side does not count


def _run_breaks(frames: np.ndarray, poses: np.ndarray, offset: int, p: ImportParams) -> list[Break]:
    """Jump / rotation / scale breaks inside one gap-free run of keyframes (``offset`` = its first index)."""
    m = len(frames)
    if m < 2:
        return []
    f = step_features(frames, poses, p)
    v, omega, mb, ma, nb, na, lb, la = (f[k] for k in ("v", "omega", "mb", "ma", "nb", "na", "lb", "la"))
    out: list[Break] = []

    jump_score = _jump_scores(f, p.min_speed_fraction)
    jump = np.nan_to_num(jump_score, nan=0.0) > p.jump_factor
    rot = omega > p.max_rotation_deg_per_frame

    # scale: an abrupt change of the step length, sustained (the medians of the full windows on both sides
    # differ by more than scale_ratio) and immediate (so do the steps just before and just after), with each
    # side steady (its short-window median within sqrt(scale_ratio) of its long-window one) and coherent (its
    # steps point one way: the median step vector is at least half the median step length). A vehicle slows
    # down and speeds up gradually, and at a stand-still its steps are jitter pointing anywhere; a new map
    # with a new scale changes every step at once and the vehicle goes on driving.
    vb = np.concatenate([[np.nan], v[:-1]])
    va = np.concatenate([v[1:], [np.nan]])
    half = 0.5 * math.log(p.scale_ratio)
    with np.errstate(divide="ignore", invalid="ignore"):
        enough = ((nb >= p.window) & (na >= p.window) & (mb > 0) & (ma > 0) & (vb > 0) & (va > 0)
                  & (lb > 0) & (la > 0))
        steady = (np.abs(np.log(mb / lb)) <= half) & (np.abs(np.log(ma / la)) <= half)
        coherent = (np.linalg.norm(f["ub"], axis=1) >= 0.5 * mb) & (np.linalg.norm(f["ua"], axis=1) >= 0.5 * ma)
        enough &= steady & coherent
    with np.errstate(divide="ignore", invalid="ignore"):
        log_w = np.where(enough, np.log(ma / mb), 0.0)
        log_a = np.where(enough, np.log(va / vb), 0.0)
    same_sign = np.sign(log_w) == np.sign(log_a)
    log_r = np.where(enough & same_sign, np.minimum(np.abs(log_w), np.abs(log_a)), 0.0)
    cand = log_r > math.log(p.scale_ratio)
    scale = np.zeros(m - 1, dtype=bool)
    # Of each run of neighbouring candidates keep one: the step between the two maps is measured half in one
    # map and half in the other, so it is the odd one out among its neighbours; score = strength + oddness.
    idx = np.flatnonzero(cand)
    if len(idx):
        tiny = 1e-12 * max(float(np.max(v)), 1e-300)
        lv = np.log(np.maximum(v, tiny))
        odd = np.zeros(m - 1)
        if m > 3:
            odd[1:-1] = np.abs(lv[1:-1] - 0.5 * (lv[:-2] + lv[2:]))
        groups = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        for grp in groups:
            scale[grp[np.argmax(log_r[grp] + odd[grp])]] = True
    # a jump or a rotation break already explains a scale change next to it
    for i in np.flatnonzero(scale):
        lo, hi = max(0, i - p.window), min(m - 1, i + p.window + 1)
        if np.any(jump[lo:hi] | rot[lo:hi]):
            scale[i] = False

    for i in range(m - 1):
        if jump[i]:
            out.append(Break(offset + i, int(frames[i]), int(frames[i + 1]), "jump", float(jump_score[i])))
        elif rot[i]:
            out.append(Break(offset + i, int(frames[i]), int(frames[i + 1]), "rotation", float(omega[i])))
        elif scale[i]:
            out.append(Break(offset + i, int(frames[i]), int(frames[i + 1]), "scale", float(math.exp(log_r[i]))))
    return out


def find_breaks(frames: np.ndarray, poses: np.ndarray, params: ImportParams) -> list[Break]:
    """Where a keyframe trajectory (frames strictly increasing) must be split, in order of position."""
    frames = np.asarray(frames, dtype=np.int64)
    poses = np.asarray(poses, dtype=np.float64)
    if len(frames) != len(poses):
        raise ValueError("find_breaks: frames and poses differ in length")
    if len(frames) > 1 and np.any(np.diff(frames) <= 0):
        raise ValueError("find_breaks: frames must be strictly increasing")
    breaks: list[Break] = []
    df = np.diff(frames)
    gap_at = np.flatnonzero(df > params.max_gap_frames)
    start = 0
    for g in list(gap_at) + [len(frames) - 1]:
        breaks.extend(_run_breaks(frames[start:g + 1], poses[start:g + 1], start, params))
        if g < len(frames) - 1:
            breaks.append(Break(int(g), int(frames[g]), int(frames[g + 1]), "gap", float(df[g])))
        start = g + 1
    breaks.sort(key=lambda b: b.index)
    return breaks


def split_at_breaks(n: int, breaks: Sequence[Break]) -> list[tuple[int, int]]:
    """Keyframe index ranges ``[(first, last), ...]`` (inclusive) between the breaks."""
    if n == 0:
        return []
    cuts = sorted({b.index for b in breaks})
    out, start = [], 0
    for c in cuts:
        out.append((start, c))
        start = c + 1
    out.append((start, n - 1))
    return out


# ----------------------------------------------------------------------------------------------------------
# interpolation
# ----------------------------------------------------------------------------------------------------------

def interpolate_segment(kf_frames: np.ndarray, kf_poses: np.ndarray,
                        frame_times: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Poses of every frame from the first to the last keyframe of a segment.

    Between keyframes ``a`` and ``b`` the fraction ``u`` is taken from the frame times when given (else from
    the frame indices); translation is ``(1 - u) t_a + u t_b``, rotation ``R_a exp(u log(R_a^T R_b))``
    (slerp). Keyframes are reproduced exactly; nothing outside ``[kf_frames[0], kf_frames[-1]]`` is made up.
    """
    kf_frames = np.asarray(kf_frames, dtype=np.int64)
    kf_poses = np.asarray(kf_poses, dtype=np.float64)
    if len(kf_frames) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
    if len(kf_frames) > 1 and np.any(np.diff(kf_frames) <= 0):
        raise ValueError("interpolate_segment: keyframe frames must be strictly increasing")
    frames = np.arange(kf_frames[0], kf_frames[-1] + 1, dtype=np.int64)
    if len(kf_frames) == 1:
        return frames, kf_poses.copy()
    k = np.clip(np.searchsorted(kf_frames, frames, side="right") - 1, 0, len(kf_frames) - 2)
    fa, fb = kf_frames[k], kf_frames[k + 1]
    if frame_times is not None:
        t = np.asarray(frame_times, dtype=np.float64)
        u = (t[frames] - t[fa]) / (t[fb] - t[fa])
    else:
        u = (frames - fa) / (fb - fa)
    u = np.clip(u, 0.0, 1.0)
    Ra = kf_poses[:-1, :3, :3]
    Rb = kf_poses[1:, :3, :3]
    w = matrix_to_axis_angle(np.swapaxes(Ra, -1, -2) @ Rb)          # one per keyframe interval
    R = Ra[k] @ axis_angle_to_matrix(w[k] * u[:, None])
    ta, tb = kf_poses[k, :3, 3], kf_poses[k + 1, :3, 3]
    out = np.zeros((len(frames), 4, 4))
    out[:, :3, :3] = R
    out[:, :3, 3] = (1.0 - u)[:, None] * ta + u[:, None] * tb
    out[:, 3, 3] = 1.0
    # keyframes exactly as given
    at_kf = np.searchsorted(frames, kf_frames)
    out[at_kf] = kf_poses
    return frames, out


# ----------------------------------------------------------------------------------------------------------
# the whole import of one trajectory
# ----------------------------------------------------------------------------------------------------------

@dataclass
class ImportResult:
    """One sequence after association, segmentation and interpolation."""

    n_frames: int                              # frames of the sequence
    keyframes: int                             # poses matched to a frame
    frames: np.ndarray                         # [K] covered frames (kept segments), increasing
    poses: np.ndarray                          # [K, 4, 4]
    segments: list[tuple[int, int]]            # kept segments, inclusive frame ranges
    dropped_segments: list[dict[str, Any]]     # {"frames": [a, b], "keyframes": (i, j), "reason": ...}
    breaks: list[Break]
    segment_keyframes: list[tuple[int, int]]   # kept segments as inclusive keyframe index ranges
    median_step: float | None                  # median per-frame step length over kept segments
    segment_median_steps: list[float]

    @property
    def frames_covered(self) -> int:
        return int(len(self.frames))

    @property
    def coverage(self) -> float:
        return self.frames_covered / self.n_frames if self.n_frames else 0.0


def import_poses(frames: np.ndarray, poses: np.ndarray, n_frames: int, params: ImportParams,
                 min_segment_frames: int, frame_times: np.ndarray | None = None) -> ImportResult:
    """Segment keyframe poses (frames strictly increasing, all in ``[0, n_frames)``) and fill every frame."""
    frames = np.asarray(frames, dtype=np.int64)
    poses = np.asarray(poses, dtype=np.float64)
    if len(frames) and (frames[0] < 0 or frames[-1] >= n_frames):
        raise ValueError("import_poses: frame index outside the sequence")
    breaks = find_breaks(frames, poses, params)
    kept, kept_kf, dropped = [], [], []
    out_frames, out_poses, medians = [], [], []
    for a, b in split_at_breaks(len(frames), breaks):
        first, last = int(frames[a]), int(frames[b])
        length = last - first + 1
        if length < min_segment_frames:
            dropped.append({"frames": [first, last], "keyframes": (a, b),
                            "reason": f"{length} frame{'s' if length != 1 else ''} < min_segment_frames "
                                      f"{min_segment_frames}"})
            continue
        f, g = interpolate_segment(frames[a:b + 1], poses[a:b + 1], frame_times)
        kept.append((first, last))
        kept_kf.append((a, b))
        out_frames.append(f)
        out_poses.append(g)
        medians.append(float(np.median(np.linalg.norm(np.diff(g[:, :3, 3], axis=0), axis=1))))
    if out_frames:
        all_f = np.concatenate(out_frames)
        all_p = np.concatenate(out_poses)
        steps = np.concatenate([np.linalg.norm(np.diff(g[:, :3, 3], axis=0), axis=1) for g in out_poses])
        median = float(np.median(steps))
    else:
        all_f, all_p, median = np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)), None
    return ImportResult(n_frames=int(n_frames), keyframes=int(len(frames)), frames=all_f, poses=all_p,
                        segments=kept, dropped_segments=dropped, breaks=breaks, segment_keyframes=kept_kf,
                        median_step=median, segment_median_steps=medians)
