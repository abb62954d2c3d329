"""The ``orbslam3`` engine: monocular ORB-SLAM3 (``pyorbslam3``) over a sequence's ``image_2`` frames.

Per sequence it writes, into one output folder (``data/trajectories/<source>/raw/<seq>/`` in the pipeline),
what ORB-SLAM users know:

* ``KeyFrameTrajectory.txt`` (TUM: ``t tx ty tz qx qy qz qw``, camera-to-world): the keyframes of **every**
  map of the run. ORB-SLAM3 saves the active map only, so the engine saves the active map each time tracking
  is lost (the state turns ``RECENTLY_LOST`` or ``LOST``: ORB-SLAM3 then relocalises in it, starts a new
  map, or resets a map of few keyframes, whose keyframes the file keeps) and at the end; a keyframe saved
  again later (after a relocalisation, or in a merged map) keeps its latest pose.
  Each map's block starts with a ``# map N ...`` comment line; every map has its own origin and scale, so
  the importer's break detection splits at the change exactly as in a user's file (the jump to the new
  origin, the new scale);
* ``CameraTrajectory.txt`` (TUM): the live pose of every frame tracked (state ``OK``), with a ``# map N``
  comment where the map changes (run.json marks a map ORB-SLAM3 reset for having too few keyframes);
* ``run.json``: frames per tracking state, the maps (frames, keyframes), frames per second, the settings
  and the vocabulary's sha256;
* ``orbslam3.log``: what ORB-SLAM3 printed, and ``settings.yaml``: the settings file it read.

ORB-SLAM3 runs its local mapping and loop closing in threads, so two runs over the same frames differ:
SLAM output is data (README, "Reproducibility").

:func:`run_sequence_isolated` (what the pipeline calls) runs each sequence in a process of its own: an ORB-SLAM3
instance keeps its vocabulary and maps after ``shutdown()`` (~235 MB a sequence at 192x640, measured), which
only the process's end gives back, and a crash in its C++ code then fails the sequence with a message instead
of killing the stage without one.

The settings follow ORB-SLAM's KITTI files (2000 features, scale 1.2, 8 levels, FAST 20 / 7) at KITTI's
size; for a smaller image the pyramid keeps only the levels whose image is at least ``min_level_pixels`` high,
and the feature count may shrink with a power of the pixel count (``feature_exponent``; 0 by default:
:func:`extractor_settings`).
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from motionhint.slam.params import OrbParams
from motionhint.errors import MotionHintError

__all__ = ["resolve_vocabulary", "extractor_settings", "settings_yaml", "require_pyorbslam3",
           "run_sequence", "run_sequence_isolated", "summary_line", "assemble_keyframes", "slam_clock",
           "file_sha256", "INSTALL_HINT", "KITTI_PIXELS"]

INSTALL_HINT = ('the orbslam3 engine needs the pyorbslam3 package (ORB-SLAM3, GPL-3.0): pip install ".[orbslam3]" '
                "(or make setup); the simulated engine runs without it")
KITTI_PIXELS = 1241 * 376          # the image size ORB-SLAM's KITTI settings are made for


def extractor_settings(orb: OrbParams, height: int, width: int) -> dict[str, Any]:
    """The ORB extractor settings for an image of ``height x width`` pixels."""
    ratio = min(1.0, (height * width) / KITTI_PIXELS)
    n_features = int(round(orb.n_features * ratio ** orb.feature_exponent))
    levels = 1
    while levels < orb.n_levels and min(height, width) / orb.scale_factor ** levels >= orb.min_level_pixels:
        levels += 1
    return {"n_features": max(100, n_features), "scale_factor": orb.scale_factor, "n_levels": levels,
            "ini_th_fast": orb.ini_th_fast, "min_th_fast": orb.min_th_fast}


def settings_yaml(K: np.ndarray, height: int, width: int, fps: float, ex: dict[str, Any]) -> str:
    """An ORB-SLAM3 monocular settings file (OpenCV YAML) for a rectified pinhole camera."""
    lines = ["%YAML:1.0", 'Camera.type: "PinHole"',
             f"Camera.fx: {float(K[0, 0])!r}", f"Camera.fy: {float(K[1, 1])!r}",
             f"Camera.cx: {float(K[0, 2])!r}", f"Camera.cy: {float(K[1, 2])!r}",
             "Camera.k1: 0.0", "Camera.k2: 0.0", "Camera.p1: 0.0", "Camera.p2: 0.0",
             f"Camera.width: {int(width)}", f"Camera.height: {int(height)}", f"Camera.fps: {float(fps)!r}",
             "Camera.RGB: 1",
             f"ORBextractor.nFeatures: {int(ex['n_features'])}",
             f"ORBextractor.scaleFactor: {float(ex['scale_factor'])!r}",
             f"ORBextractor.nLevels: {int(ex['n_levels'])}",
             f"ORBextractor.iniThFAST: {int(ex['ini_th_fast'])}",
             f"ORBextractor.minThFAST: {int(ex['min_th_fast'])}",
             # read by ORB-SLAM3's drawers even without a viewer
             "Viewer.KeyFrameSize: 0.05", "Viewer.KeyFrameLineWidth: 1.0", "Viewer.GraphLineWidth: 0.9",
             "Viewer.PointSize: 2.0", "Viewer.CameraSize: 0.08", "Viewer.CameraLineWidth: 3.0",
             "Viewer.ViewpointX: 0.0", "Viewer.ViewpointY: -0.7", "Viewer.ViewpointZ: -1.8",
             "Viewer.ViewpointF: 500.0"]
    return "\n".join(lines) + "\n"


def require_pyorbslam3() -> Any:
    """``pyorbslam3``, or a MotionHintError saying what to install."""
    try:
        import pyorbslam3
    except ImportError as e:
        raise MotionHintError(f"{INSTALL_HINT} ({e})", "params.yaml") from None
    return pyorbslam3


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


@contextlib.contextmanager
def _stdout_to(path: Path) -> Iterator[None]:
    """Send file descriptor 1 (ORB-SLAM3's std::cout) to ``path`` for the block."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)


def _tum_line(t: float, T: np.ndarray) -> str:
    from motionhint.geometry import matrix_to_quat, project_to_so3

    q = matrix_to_quat(project_to_so3(T[:3, :3]))          # (x, y, z, w)
    x, y, z = (float(v) for v in T[:3, 3])
    return f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"


def _read_tum_blocks(path: Path) -> list[tuple[float, np.ndarray]]:
    from motionhint.trajectory import read_trajectory

    if not path.is_file() or not path.read_text(encoding="utf-8").strip():
        return []
    traj = read_trajectory(path, "tum")
    assert traj.stamps is not None
    return [(float(t), p) for t, p in zip(traj.stamps, traj.poses)]


RECENTLY_LOST_S = 3.0   # ORB-SLAM3 (no IMU) starts a new map after this much image time without relocalising
MAX_STEP_S = 0.9        # an inertial ORB-SLAM3 treats a step of more than 1 s as a gap: stay below it


def slam_clock(times: np.ndarray, relocalisation_frames: int | None) -> np.ndarray:
    """The timestamps fed to ORB-SLAM3: the frames' own times, or (``relocalisation_frames`` = N) those times
    sped up so that N frame steps of the median step take ORB-SLAM3's 3 s. Monocular ORB-SLAM3 uses image time
    only for that rule (and for its output files, which the engine maps back to frames), so this shortens or
    lengthens the relocalisation window and nothing else. A speed-up whose step would exceed 0.9 s is refused."""
    times = np.asarray(times, dtype=np.float64)
    if relocalisation_frames is None or len(times) < 2:
        return times.copy()
    step = float(np.median(np.diff(times)))
    if not step > 0:
        raise MotionHintError("times.txt: the frame times do not increase")
    scale = RECENTLY_LOST_S / (relocalisation_frames * step)
    if scale * step > MAX_STEP_S:
        raise MotionHintError(f"trajectories.orbslam3.relocalisation_frames={relocalisation_frames}: a frame step "
                              f"of {scale * step:.2f} s of ORB-SLAM3's clock would exceed {MAX_STEP_S} s (use >= "
                              f"{int(np.ceil(RECENTLY_LOST_S / MAX_STEP_S))})")
    return (times - times[0]) * scale + times[0]


def assemble_keyframes(saves: list[list[tuple[float, np.ndarray]]], frame_times: np.ndarray,
                       tolerance_s: float = 1e-4) -> list[tuple[int, int, np.ndarray]]:
    """One keyframe list from the maps saved along a run: ``(frame, save index, pose)`` in frame order.

    Each save holds one map's keyframes (timestamps); a frame saved again later (ORB-SLAM3 merged the map
    that held it into the active one) keeps its latest pose."""
    latest: dict[int, tuple[int, np.ndarray]] = {}
    for s, entries in enumerate(saves):
        for t, pose in entries:
            i = int(np.argmin(np.abs(frame_times - t)))
            if abs(frame_times[i] - t) > tolerance_s:
                raise MotionHintError(f"ORB-SLAM3 saved a keyframe at {t:.6f} s, which is no frame time")
            latest[i] = (s, pose)
    return [(f, s, p) for f, (s, p) in sorted(latest.items())]


def resolve_vocabulary(vocabulary_dir: str | Path, p: Any) -> Path:
    """The vocabulary file that ``<vocabulary_dir>/vocabulary.json`` (the orb_vocabulary stage's) names;
    it must agree with ``trajectories.orbslam3.vocabulary`` (p)."""
    import json

    from motionhint.slam.params import VOCABULARY_FILE, VOCABULARY_INFO

    info_path = Path(vocabulary_dir) / VOCABULARY_INFO
    if not info_path.is_file():
        raise MotionHintError("no vocabulary.json: the source's path must be the orb_vocabulary stage's folder "
                              "(trajectories.orbslam3.vocabulary_dir; dvc repro orb_vocabulary)", info_path)
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise MotionHintError(f"cannot read ({e})", info_path) from None
    if info.get("built"):
        return Path(vocabulary_dir) / VOCABULARY_FILE
    if p.vocabulary:
        if info.get("vocabulary") != p.vocabulary:
            raise MotionHintError(f"written for vocabulary {info.get('vocabulary')!r}, but "
                                  f"trajectories.orbslam3.vocabulary is {p.vocabulary!r}: rerun orb_vocabulary",
                                  info_path)
        return Path(p.vocabulary)
    raise MotionHintError(f"the orb_vocabulary stage built no vocabulary ({info.get('reason')}): list training "
                          "sequences in trajectories.orbslam3.build.sequences or set trajectories.orbslam3.vocabulary",
                          info_path)


def run_sequence(sequence_dir: str | Path, out_dir: str | Path, vocabulary: str | Path,
                 orb: OrbParams, progress: bool = True, label: str = "",
                 log: Callable[[str], None] = print,
                 relocalisation_frames: int | None = None, pace: float | None = None) -> dict[str, Any]:
    """Run monocular ORB-SLAM3 over ``sequence_dir/image_2`` (camera from ``calib.txt`` P2, times from
    ``times.txt``); write the files of the module docstring into ``out_dir`` (created); return run.json.

    ``relocalisation_frames``: how many frames ORB-SLAM3 tries to relocalise in a lost map before it starts a
    new one (None: its own 3 s of image time); see :func:`slam_clock`. ``pace``: frames are fed no faster than
    ``pace`` x the camera's rate (the times of times.txt), as ORB-SLAM's examples do (None: as fast as it
    tracks)."""
    from motionhint.kitti import KittiSequence
    from motionhint.fileio import write_json

    pos = require_pyorbslam3()
    import cv2

    seq = KittiSequence(sequence_dir)
    vocabulary = Path(vocabulary)
    if not vocabulary.is_file():
        raise MotionHintError("ORB vocabulary not found (build it with the orb_vocabulary stage, or set "
                              "trajectories.orbslam3.vocabulary to the official ORBvoc.txt)", vocabulary)
    times = seq.times
    n = seq.num_frames
    clock = slam_clock(times, relocalisation_frames)
    height, width = seq.image_size
    K = seq.intrinsics()
    fps_cam = 1.0 / float(np.median(np.diff(times))) if n > 1 else 10.0
    ex = extractor_settings(orb, height, width)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = out / "settings.yaml"
    settings.write_text(settings_yaml(K, height, width, fps_cam, ex), encoding="utf-8")
    log_path = out / "orbslam3.log"
    log_path.write_bytes(b"")
    states = np.zeros(n, dtype=np.int64)
    valid = np.zeros(n, dtype=bool)
    poses = np.zeros((n, 4, 4))
    map_of = np.full(n, -1, dtype=np.int64)
    tracked = np.zeros(n, dtype=np.int64)
    saves: list[list[tuple[float, np.ndarray]]] = []
    TS = pos.TrackingState
    OK_STATES = {int(TS.OK), int(getattr(TS, "OK_KLT", TS.OK))}
    t_load = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, desc=f"ORB-SLAM3 {label or seq.name}", unit="frame", file=sys.stderr,
                   dynamic_ncols=True, mininterval=1.0)
    with _stdout_to(log_path):
        slam = pos.Slam(str(vocabulary), str(settings), pos.Sensor.MONOCULAR)
        load_s = time.perf_counter() - t_load
        t0 = time.perf_counter()
        current_map, in_map, prev_ok = -1, False, False
        losses = relocalisations = 0
        prev_state = None
        discarded: list[bool] = []
        save_map: list[int] = []
        try:
            for i in range(n):
                sys.audit("motionhint.read", str(seq.image_path(i)))   # OpenCV reads without Python's open
                img = cv2.imread(str(seq.image_path(i)), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise MotionHintError("cannot read image (missing, unreadable or corrupt)", seq.image_path(i))
                if pace is not None:                         # the frame's time, at pace x the camera's rate
                    wait = t0 + (times[i] - times[0]) / pace - time.perf_counter()
                    if wait > 0:
                        time.sleep(wait)
                if _parent_pid is not None and i % 50 == 0 and os.getppid() != _parent_pid:
                    raise MotionHintError("the stage that started this ORB-SLAM3 run has ended", seq.path)
                r = slam.track_monocular(img, float(clock[i]))
                st = int(r.state)
                states[i] = st
                tracked[i] = int(r.num_tracked_points)
                if st in OK_STATES and not in_map:          # an initialisation: a new map
                    current_map += 1
                    in_map = True
                    discarded.append(False)
                elif in_map and st not in OK_STATES and st not in (int(TS.RECENTLY_LOST), int(TS.LOST)):
                    in_map = False                           # ORB-SLAM3 reset a map too small to keep
                    discarded[current_map] = True
                if prev_ok and st not in OK_STATES:
                    losses += 1                              # tracking lost (relocalised, a new map, or a reset)
                if in_map and st in OK_STATES and prev_state == int(TS.RECENTLY_LOST):
                    relocalisations += 1                     # back in the map it lost
                prev_state = st
                if in_map and st in OK_STATES and bool(r.pose_valid):
                    valid[i] = True
                    poses[i] = np.asarray(r.pose_wc, dtype=np.float64)
                    map_of[i] = current_map
                if in_map and (st == int(TS.LOST) or (st == int(TS.RECENTLY_LOST) and prev_ok)):
                    # tracking was just lost: save the map's keyframes while it exists (ORB-SLAM3 starts a new
                    # map after LOST, and resets a map of few keyframes, whose keyframes then vanish; a
                    # relocalisation keeps the map, and its later save supersedes this one)
                    tmp = out / f".map{current_map}.tum"
                    slam.save_keyframe_trajectory_tum(str(tmp))
                    saves.append(_read_tum_blocks(tmp))
                    save_map.append(current_map)
                    tmp.unlink(missing_ok=True)
                    if st == int(TS.LOST):
                        in_map = False
                prev_ok = st in OK_STATES
                if bar is not None:
                    bar.update(1)
            seconds = time.perf_counter() - t0
            if in_map:
                tmp = out / f".map{current_map}.tum"
                slam.save_keyframe_trajectory_tum(str(tmp))
                saves.append(_read_tum_blocks(tmp))
                save_map.append(current_map)
                tmp.unlink(missing_ok=True)
        finally:
            slam.shutdown()
            if bar is not None:
                bar.close()
    kfs = assemble_keyframes(saves, clock)
    kf_lines: list[str] = []
    last = None
    for f, s, p in kfs:
        if save_map[s] != last:
            kf_lines.append(f"# map {save_map[s]}: keyframes saved when ORB-SLAM3 lost track in this map "
                            "(own origin and scale)")
            last = save_map[s]
        kf_lines.append(_tum_line(float(times[f]), p))
    (out / "KeyFrameTrajectory.txt").write_text("\n".join(kf_lines) + ("\n" if kf_lines else ""),
                                               encoding="utf-8")
    cam_lines: list[str] = []
    last = None
    for i in np.flatnonzero(valid):
        if map_of[i] != last:
            cam_lines.append(f"# map {int(map_of[i])}")
            last = map_of[i]
        cam_lines.append(_tum_line(float(times[i]), poses[i]))
    (out / "CameraTrajectory.txt").write_text("\n".join(cam_lines) + ("\n" if cam_lines else ""),
                                             encoding="utf-8")
    names = {int(v): k for k, v in TS.__members__.items()}
    counts = collections.Counter(names.get(int(s), str(int(s))) for s in states)
    maps = []
    for m in range(current_map + 1):
        fr = np.flatnonzero(map_of == m)
        maps.append({"map": m, "first_frame": int(fr[0]) if len(fr) else None,
                     "last_frame": int(fr[-1]) if len(fr) else None, "frames_with_pose": int(len(fr)),
                     "keyframes": int(sum(1 for _, s, _ in kfs if save_map[s] == m)),
                     "discarded_by_orbslam3": bool(discarded[m])})
    info: dict[str, Any] = {
        "engine": "orbslam3",
        "pyorbslam3": getattr(pos, "__version__", None) or _dist_version("pyorbslam3"),
        "sequence": str(sequence_dir),
        "frames": int(n),
        "image_size": [int(height), int(width)],
        "frames_per_state": dict(sorted(counts.items())),
        "frames_with_pose": int(valid.sum()),
        "tracked_share": float(valid.mean()) if n else 0.0,
        "maps": len(maps),
        "losses": losses,
        "relocalisations": relocalisations,
        "per_map": maps,
        "keyframes": len(kfs),
        "median_tracked_points": float(np.median(tracked[valid])) if valid.any() else 0.0,
        "seconds": seconds,
        "load_seconds": load_s,
        "frames_per_second": n / seconds if seconds > 0 else None,
        "relocalisation_frames": relocalisation_frames,
        "pace": pace,
        "slam_clock_scale": float((clock[-1] - clock[0]) / (times[-1] - times[0])) if n > 1 else 1.0,
        "vocabulary": str(vocabulary),
        "vocabulary_sha256": file_sha256(vocabulary),
        "extractor": ex,
        "camera": {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                   "fps": fps_cam},
    }
    write_json(out / "run.json", info)
    log(summary_line(info, label or seq.name))
    return info


def summary_line(info: dict[str, Any], label: str) -> str:
    """The one line a run of :func:`run_sequence` logs."""
    return (f"{label}: ORB-SLAM3 {info['frames_with_pose']}/{info['frames']} frames with a pose "
            f"({info['tracked_share']:.1%}) in {info['maps']} map(s), {info['keyframes']} keyframes, "
            f"{info['frames_per_second'] or 0:.1f} frames/s")


_parent_pid: int | None = None       # set in a run_sequence_isolated child: the run stops when its parent ends


def _isolated_child(conn: Any, parent_pid: int, reads_log: str | None, args: tuple, kwargs: dict) -> None:
    """The child of :func:`run_sequence_isolated`: run the sequence, send ("ok", run.json) or ("error", exception)."""
    global _parent_pid
    _parent_pid = parent_pid
    import signal

    def stop(signum: int, frame: Any) -> None:  # terminate(): leave through run_sequence's shutdown, not mid-run
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    if reads_log:                        # the stage's record of the files it reads covers its children's too
        from motionhint.stage import record_reads

        record_reads(reads_log)
    try:
        result: tuple[str, Any] = ("ok", run_sequence(*args, log=lambda m: None, **kwargs))
    except BaseException as e:           # noqa: BLE001 - every failure goes back to the parent, which raises it
        result = ("error", e)
    try:
        try:
            conn.send(result)
        except (OSError, EOFError):      # the parent is gone (it stopped, and terminated this run)
            pass
        except Exception:                # an exception that does not pickle: its text
            e = result[1]
            conn.send(("error", MotionHintError(f"{type(e).__name__}: {e}", args[0])))
    except (OSError, EOFError):
        pass
    finally:
        conn.close()


def run_sequence_isolated(sequence_dir: str | Path, out_dir: str | Path, vocabulary: str | Path,
                          orb: OrbParams, progress: bool = True, label: str = "",
                          log: Callable[[str], None] = print, **kwargs: Any) -> dict[str, Any]:
    """:func:`run_sequence` in a fresh child process (spawned; its errors are raised here as they were raised
    there); the memory ORB-SLAM3 holds is given back when it ends. Same arguments, same result. When the caller
    stops (SIGTERM, Ctrl-C: an exception here), the child is terminated at once, not waited for."""
    import multiprocessing

    from motionhint.stage import READS_LOG_ENV

    ctx = multiprocessing.get_context("spawn")
    args = (str(sequence_dir), str(out_dir), str(vocabulary), orb)
    kw = {"progress": progress, "label": label, **kwargs}
    receiver, sender = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_isolated_child, args=(sender, os.getpid(), os.environ.get(READS_LOG_ENV), args, kw),
                       name=f"orbslam3-{label or Path(sequence_dir).name}")
    proc.start()
    sender.close()                       # the child holds the only sending end: its death ends recv() with EOF
    try:
        try:
            status, payload = receiver.recv()
        except EOFError:
            proc.join()
            code = proc.exitcode
            if progress:
                sys.stderr.write("\n")            # past the child's unfinished progress bar
            how = (f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}")
            raise MotionHintError(f"ORB-SLAM3's process ended without a result ({how}: a crash in its C++ code, "
                                  "or the system's out-of-memory killer)", sequence_dir) from None
        proc.join()
    finally:
        receiver.close()
        if proc.is_alive():
            proc.terminate()
            proc.join(10)
            if proc.is_alive():
                proc.kill()
                proc.join()
    if status == "error":
        raise payload
    info = payload
    log(summary_line(info, label or Path(sequence_dir).name))
    return info


def _dist_version(name: str) -> str | None:
    try:
        from importlib.metadata import version
        return version(name)
    except Exception:       # noqa: BLE001 - metadata is optional
        return None

