"""SLAM trajectories -> per-frame, segmented, quality-gated trajectories (pure logic, no I/O).

The ``import_trajectories`` stage and the ``motionhint import-trajectories`` command read files and write
results (see :mod:`motionhint.importer_io`); everything they compute lives here:

* **params** of the ``trajectories:`` section as strict dataclasses (:func:`trajectories_params`);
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
  linear, rotation slerp, parametrised by the frame times), never beyond the first or last keyframe;
* **metrics** of a sequence from per-segment alignments (:func:`combine_segment_metrics`), since maps with
  different scales cannot share one similarity transform;
* the **quality gate** (:func:`quality_gate`): which sequences are kept, and the reason for every drop.

Poses are 4x4 float64 camera-to-world matrices (docs/architecture.md); frame indices are int64.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np

from motionhint.config import from_dict, require
from motionhint.errors import ParamsError
from motionhint.geometry import axis_angle_to_matrix, matrix_to_axis_angle, rotation_angle
from motionhint.slam.params import Orbslam3Params

__all__ = [
    "FORMATS", "ENGINES", "RunParams", "SourceParams", "ImportParams", "QualityParams", "TrajectoriesParams",
    "trajectories_params", "Association", "associate_stamps", "Break", "step_features", "find_breaks", "split_at_breaks",
    "interpolate_segment", "ImportResult", "import_poses", "segment_path_length", "combine_segment_metrics",
    "QualityDecision", "quality_gate", "is_excluded",
]

FORMATS = ("auto", "kitti", "kitti-indexed", "tum", "euroc-ns")
Format = Literal["auto", "kitti", "kitti-indexed", "tum", "euroc-ns"]


# ----------------------------------------------------------------------------------------------------------
# params
# ----------------------------------------------------------------------------------------------------------

ENGINES = ("executable", "orbslam3", "simulated")


@dataclass
class RunParams:
    """How a source's trajectories are produced before importing (``engine``).

    ``executable`` (ORB-SLAM2's ``mono_kitti`` contract): the command is ``executable vocabulary settings
    <dataset>/sequences/NN``, run in a fresh temporary folder; it must leave ``output``
    (``KeyFrameTrajectory.txt``) there. ``settings`` is one file, or a mapping ``sequence -> file`` (KITTI
    needs KITTI00-02.yaml, KITTI03.yaml and KITTI04-12.yaml); a ``{seq}`` in a single file name is replaced by
    the sequence name.

    ``orbslam3``: monocular ORB-SLAM3 (the ``pyorbslam3`` package) over ``<dataset>/sequences/NN/image_2``
    (:mod:`motionhint.slam`; vocabulary and extractor settings from ``trajectories.orbslam3``); it writes
    ``KeyFrameTrajectory.txt`` (tum), ``CameraTrajectory.txt`` and ``run.json`` per sequence.

    ``simulated``: nothing runs; the files are ``path``/``pattern`` as the ``synthesize`` stage wrote them
    (the simulated ORB-SLAM2 of :mod:`motionhint.synthetic.orbslam_sim`), as without ``run``.
    """

    engine: str = "executable"
    executable: str = ""
    vocabulary: str = ""
    settings: str | dict[str, str] = ""
    timeout_s: float = 7200.0
    output: str = "KeyFrameTrajectory.txt"

    def validate(self, where: str) -> None:
        require(self.engine in ENGINES, f"{where}.engine", f"must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine == "executable":
            require(bool(self.executable), f"{where}.executable", "must name the executable")
            for key in ("vocabulary", "settings"):
                require(bool(getattr(self, key)), where, f"missing required key {key!r} (engine executable)")
        else:
            for key in ("executable", "vocabulary", "settings"):
                require(not getattr(self, key), f"{where}.{key}",
                        f"belongs to engine executable, not {self.engine} (the orbslam3 engine's vocabulary is "
                        "trajectories.orbslam3.vocabulary)")
        require(self.timeout_s > 0, f"{where}.timeout_s", f"must be > 0, got {self.timeout_s}")
        require(bool(self.output) and "/" not in self.output, f"{where}.output",
                f"must be a plain file name, got {self.output!r}")

    def settings_for(self, seq: str, where: str = "run") -> str:
        if isinstance(self.settings, dict):
            if seq not in self.settings:
                raise ParamsError(f"{where}.settings: no settings file for sequence {seq} "
                                  f"(listed: {', '.join(sorted(self.settings))})", "params.yaml")
            return self.settings[seq]
        return self.settings.replace("{seq}", seq)


@dataclass
class SourceParams:
    """One named trajectory source: where its files are, how they are named and read, which dataset."""

    path: str
    pattern: str
    format: Format
    dataset: str
    sequences: list[str]
    run: RunParams | None = None

    def validate(self, where: str) -> None:
        require("{seq}" in self.pattern, f"{where}.pattern", f"must contain {{seq}}, got {self.pattern!r}")
        try:
            self.pattern.format(seq="00")
        except (KeyError, IndexError, ValueError) as e:
            raise ParamsError(f"{where}.pattern: only {{seq}} may be substituted, got {self.pattern!r} ({e})",
                              "params.yaml") from None
        require(len(self.sequences) > 0, f"{where}.sequences", "must list at least one sequence")
        require(len(set(self.sequences)) == len(self.sequences), f"{where}.sequences",
                f"has duplicates: {self.sequences}")
        for s in self.sequences:
            require(bool(s) and "/" not in s, f"{where}.sequences", f"bad sequence name {s!r}")

    def file_for(self, seq: str) -> str:
        return self.pattern.format(seq=seq)


@dataclass
class ImportParams:
    """Association, segmentation and interpolation (shared by every source)."""

    # a timestamp belongs to the nearest frame of times.txt when closer than this (seconds)
    stamp_tolerance_s: float = 0.01
    # split where consecutive poses are more than this many frames apart (tracking lost)
    max_gap_frames: int = 20
    # split where one step differs from the motion on both its sides by more than jump_factor x that motion
    # (the step from one map to the origin of the next; KITTI's real drives reach 2.8 at most)
    jump_factor: float = 4.0
    # split where the step length changes abruptly by more than this factor (a new map with a new scale)
    scale_ratio: float = 4.0
    # split where consecutive poses rotate faster than this (degrees per frame; KITTI's drives reach 4.8)
    max_rotation_deg_per_frame: float = 8.0
    # keyframe steps on each side of a step for its local medians (the steadiness test looks 10x as far)
    window: int = 5
    # a jump is measured against at least this fraction of the longer-view median step (so that the jitter
    # of a vehicle at a stand-still is no jump)
    min_speed_fraction: float = 0.25

    def validate(self, where: str) -> None:
        require(self.stamp_tolerance_s > 0, f"{where}.stamp_tolerance_s", "must be > 0")
        require(self.max_gap_frames >= 1, f"{where}.max_gap_frames", "must be >= 1")
        require(self.jump_factor > 1, f"{where}.jump_factor", "must be > 1")
        require(self.scale_ratio > 1, f"{where}.scale_ratio", "must be > 1")
        require(self.max_rotation_deg_per_frame > 0, f"{where}.max_rotation_deg_per_frame", "must be > 0")
        require(self.window >= 2, f"{where}.window", "must be >= 2")
        require(0 <= self.min_speed_fraction < 1, f"{where}.min_speed_fraction", "must be in [0, 1)")


@dataclass
class QualityParams:
    """The quality gate: which imported sequences are kept."""

    # segments shorter than this (frames) are dropped; 21 = PPnet's window (20 inputs + the target)
    min_segment_frames: int = 21
    # a sequence is kept only if its kept segments cover at least this fraction of its frames
    min_coverage: float = 0.5
    # ... and (where the dataset has poses/NN.txt) its per-segment 7-DoF t_err is at most this (%)
    max_t_err_pct: float | None = None
    # ... and at most this fraction of its timestamps matched no frame
    max_unmatched_fraction: float = 0.05
    # manual exclusions: "NN" (any source) or "<source>/NN"
    exclude: list[str] = field(default_factory=list)
    # a listed sequence without a trajectory file: an error (false) or a reported drop (true)
    allow_missing: bool = False
    # the stage fails when fewer sequences than this survive the gate
    min_kept_sequences: int = 1
    # segment lengths (m of ground-truth path) and start-frame step of the report's t_err / r_err
    metrics_segment_lengths: list[float] = field(
        default_factory=lambda: [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0])
    metrics_step_size: int = 10

    def validate(self, where: str) -> None:
        require(self.min_segment_frames >= 2, f"{where}.min_segment_frames", "must be >= 2")
        require(0 <= self.min_coverage <= 1, f"{where}.min_coverage", "must be in [0, 1]")
        require(self.max_t_err_pct is None or self.max_t_err_pct > 0, f"{where}.max_t_err_pct",
                "must be > 0 (or null: no limit)")
        require(0 <= self.max_unmatched_fraction <= 1, f"{where}.max_unmatched_fraction", "must be in [0, 1]")
        require(self.min_kept_sequences >= 0, f"{where}.min_kept_sequences", "must be >= 0")
        require(len(self.metrics_segment_lengths) > 0 and all(x > 0 for x in self.metrics_segment_lengths),
                f"{where}.metrics_segment_lengths", "must be a non-empty list of positive lengths")
        require(self.metrics_step_size >= 1, f"{where}.metrics_step_size", "must be >= 1")
        for e in self.exclude:
            require(bool(e) and e.count("/") <= 1 and all(e.split("/")), f"{where}.exclude",
                    f"entries are 'NN' or 'source/NN', got {e!r}")


@dataclass
class TrajectoriesParams:
    """The whole ``trajectories:`` section (``import`` is a Python keyword, hence ``import_``)."""

    out: str
    sources: dict[str, SourceParams]
    import_: ImportParams
    quality: QualityParams
    orbslam3: Orbslam3Params = field(default_factory=Orbslam3Params)

    def source(self, name: str) -> SourceParams:
        if name not in self.sources:
            raise ParamsError(f"trajectories.sources: no source named {name!r} "
                              f"(known: {', '.join(sorted(self.sources))})", "params.yaml")
        return self.sources[name]

    def as_dict(self) -> dict[str, Any]:
        from motionhint.config import to_dict

        return {"out": self.out, "sources": to_dict(self.sources), "import": to_dict(self.import_),
                "quality": to_dict(self.quality), "orbslam3": to_dict(self.orbslam3)}


def trajectories_params(section: Any, where: str = "trajectories") -> TrajectoriesParams:
    """Build :class:`TrajectoriesParams` from the params section (strict: unknown keys are errors)."""
    if not isinstance(section, dict):
        raise ParamsError(f"{where}: expected a mapping, got {section!r}", "params.yaml")
    known = {"out", "sources", "import", "quality", "orbslam3"}
    unknown = sorted(set(section) - known)
    if unknown:
        raise ParamsError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                          f"(known: {', '.join(sorted(known))})", "params.yaml")
    out = section.get("out")
    if not isinstance(out, str) or not out:
        raise ParamsError(f"{where}.out: expected a folder name, got {out!r}", "params.yaml")
    sources = section.get("sources")
    if not isinstance(sources, dict) or not sources:
        raise ParamsError(f"{where}.sources: expected a non-empty mapping of named sources", "params.yaml")
    built = {}
    for name, value in sources.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise ParamsError(f"{where}.sources: bad source name {name!r}", "params.yaml")
        # ``run`` is built on its own so that its messages name the key at fault (a Union hides them)
        run = value.get("run") if isinstance(value, dict) else None
        rest = {k: v for k, v in value.items() if k != "run"} if isinstance(value, dict) else value
        built[name] = from_dict(SourceParams, rest, f"{where}.sources.{name}")
        if run is not None:
            built[name].run = from_dict(RunParams, run, f"{where}.sources.{name}.run")
    return TrajectoriesParams(
        out=out, sources=built,
        import_=from_dict(ImportParams, section.get("import"), f"{where}.import"),
        quality=from_dict(QualityParams, section.get("quality"), f"{where}.quality"),
        orbslam3=from_dict(Orbslam3Params, section.get("orbslam3"), f"{where}.orbslam3"))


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


# ----------------------------------------------------------------------------------------------------------
# metrics and the quality gate
# ----------------------------------------------------------------------------------------------------------

def segment_path_length(poses: np.ndarray) -> float:
    """Length of the path through the positions of ``poses[N, 4, 4]``."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))


_COMBINED = ("t_err_pct", "r_err_deg_per_100m", "ate_m")


def combine_segment_metrics(per_segment: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """Length-weighted means of per-segment ``t_err_pct``, ``r_err_deg_per_100m`` and ``ate_m``.

    Each entry holds ``length_m`` (ground-truth path length of the segment) and the metrics; a metric that
    is missing, None or NaN in a segment (e.g. t_err of a segment shorter than the shortest evaluation
    length) is left out of that metric's mean. A metric no segment has is None.
    """
    out: dict[str, float | None] = {}
    for key in _COMBINED:
        num = den = 0.0
        for s in per_segment:
            val, w = s.get(key), float(s.get("length_m", 0.0))
            if val is None or not math.isfinite(float(val)) or w <= 0:
                continue
            num += w * float(val)
            den += w
        out[key] = num / den if den > 0 else None
    out["length_m"] = float(sum(float(s.get("length_m", 0.0)) for s in per_segment))
    return out


def is_excluded(exclude: Sequence[str], source: str, seq: str) -> str | None:
    """The exclude entry that removes ``seq`` of ``source`` (``"NN"`` or ``"source/NN"``), or None."""
    for e in exclude:
        if e == seq or e == f"{source}/{seq}":
            return e
    return None


@dataclass
class QualityDecision:
    kept: bool
    reasons: list[str] = dataclasses.field(default_factory=list)

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "passed the quality gate"


def quality_gate(result: ImportResult | None, quality: QualityParams, source: str, seq: str, *,
                 n_stamps: int = 0, n_unmatched: int = 0, t_err_pct: float | None = None,
                 t_err_is_ground_truth: bool = False, missing: bool = False) -> QualityDecision:
    """Keep or drop one sequence; every failed check adds its reason.

    ``t_err_pct`` counts only when it comes from the dataset's ground truth (``t_err_is_ground_truth``):
    diagnostic poses of sequences without public ground truth are reported, never used to choose data.
    """
    reasons: list[str] = []
    entry = is_excluded(quality.exclude, source, seq)
    if entry is not None:
        reasons.append(f"excluded by trajectories.quality.exclude ({entry!r})")
    if missing:
        reasons.append("no trajectory file")
        return QualityDecision(False, reasons)
    if result is None:
        reasons.append("nothing imported")
        return QualityDecision(False, reasons)
    if not result.segments:
        longest = max((d["frames"][1] - d["frames"][0] + 1 for d in result.dropped_segments), default=0)
        reasons.append(f"no segment of at least {quality.min_segment_frames} frames (longest: {longest})")
    elif result.coverage < quality.min_coverage:
        reasons.append(f"coverage {result.coverage:.3f} < min_coverage {quality.min_coverage}")
    if n_stamps > 0 and n_unmatched / n_stamps > quality.max_unmatched_fraction:
        reasons.append(f"{n_unmatched} of {n_stamps} timestamps match no frame "
                       f"({n_unmatched / n_stamps:.3f} > max_unmatched_fraction {quality.max_unmatched_fraction})")
    if (t_err_is_ground_truth and quality.max_t_err_pct is not None and t_err_pct is not None
            and t_err_pct > quality.max_t_err_pct):
        reasons.append(f"t_err {t_err_pct:.3f}% > max_t_err_pct {quality.max_t_err_pct}")
    return QualityDecision(not reasons, reasons)
