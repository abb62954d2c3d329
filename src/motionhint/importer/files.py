"""The I/O edges of trajectory import: one file (``motionhint import-trajectories``) or a whole named source.

Pure logic (association, segmentation, interpolation: :mod:`motionhint.importer.segments`; the quality gate:
:mod:`motionhint.importer.quality`) needs no files; this module reads trajectory files and datasets, runs an
optional SLAM executable, computes the report's errors through :mod:`motionhint.evaluation.odometry`, and writes
results atomically:

* :func:`import_file` - one trajectory file -> :class:`FileImport` (the per-frame result and its report);
* :func:`import_source` - every sequence of a named source of params ``trajectories.sources`` ->
  ``<out>/<source>/{NN.txt, segments.json, report.json}`` written as one atomic folder;
* :func:`run_slam` - ORB-SLAM2's ``mono_kitti`` contract (``exe vocabulary settings sequence_dir``, writes
  ``KeyFrameTrajectory.txt`` in its working folder), run in a temporary folder with a timeout;
* :func:`source_metrics` - a source's figures for its metrics file.

The ``import-trajectories`` subcommand (argument parsing) is :mod:`motionhint.cli.import_trajectories`.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from motionhint.errors import DatasetError, FormatError, MotionHintError
from motionhint.fileio import atomic_dir, write_json
from motionhint.importer.params import FORMATS, ImportParams, QualityParams, RunParams, TrajectoriesParams
from motionhint.importer.quality import (QualityDecision, combine_segment_metrics, is_excluded, quality_gate,
                                         segment_path_length)
from motionhint.importer.segments import ImportResult, associate_stamps, import_poses
from motionhint.trajectory import Trajectory, detect_format, read_trajectory, write_trajectory

__all__ = ["FileImport", "Keyframes", "read_keyframes", "import_file", "segment_errors", "import_source", "run_slam",
           "sequence_times", "source_metrics", "errors_text", "README_SECTION"]

# how many line numbers of unmatched stamps a report lists
_MAX_LISTED_LINES = 20
_DIAGNOSTIC_NOTE = ("diagnostic only: poses of a sequence without public ground truth, reported to judge the "
                    "import; never used by the quality gate or for training")


# ----------------------------------------------------------------------------------------------------------
# reading one file
# ----------------------------------------------------------------------------------------------------------

def _data_lines(path: Path) -> np.ndarray:
    """1-based numbers of the data lines (not blank, not ``#``), the lines the trajectory reader parses."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return np.zeros(0, dtype=np.int64)        # the reader reports the real problem
    nums = [i for i, line in enumerate(text.splitlines(), 1) if line.strip() and not line.strip().startswith("#")]
    return np.asarray(nums, dtype=np.int64)


@dataclasses.dataclass
class Keyframes:
    """Poses of a file associated with frames: what segmentation works on."""

    path: Path
    fmt: str                    # the resolved format
    n_frames: int
    frames: np.ndarray          # [M] increasing frame indices of the matched poses
    poses: np.ndarray           # [M, 4, 4]
    lines: np.ndarray           # [M] line numbers of those poses in the file
    n_input: int                # poses in the file
    unmatched_lines: np.ndarray  # line numbers of timestamps that match no frame
    max_residual_s: float | None


def read_keyframes(path: str | Path, fmt: str, frame_times: np.ndarray | None,
                   tolerance_s: float, times_path: str | Path | None = None) -> Keyframes:
    """Read a trajectory file and give each pose its frame index.

    ``kitti``: pose line i is frame i (the file must have one pose per frame); ``kitti-indexed``: the file's
    indices (inside the sequence); ``tum`` / ``euroc-ns``: the nearest frame time within ``tolerance_s``;
    stamps outside the sequence are errors, stamps between frames beyond the tolerance are counted as
    unmatched and left out. ``frame_times`` (``times.txt``) may be None for the kitti formats only.
    """
    path = Path(path)
    if fmt not in FORMATS:
        raise FormatError(f"unknown trajectory format {fmt!r} (expected one of {', '.join(FORMATS)})",
                          path)
    resolved = detect_format(path) if fmt == "auto" else fmt
    traj = read_trajectory(path, resolved)
    lines = _data_lines(path)
    if len(lines) != len(traj):             # cannot happen with the reader's rules; keep messages honest
        lines = np.arange(1, len(traj) + 1, dtype=np.int64)
    where_times = times_path if times_path is not None else "times.txt"
    n = len(traj)
    empty = np.zeros(0, dtype=np.int64)
    if resolved == "kitti":
        if frame_times is not None and n != len(frame_times):
            raise FormatError(f"a kitti-format file has one pose per frame, but this one has {n} poses for the "
                              f"{len(frame_times)} frames of {where_times} (use kitti-indexed for a subset of "
                              f"frames)", path)
        return Keyframes(path, resolved, n, np.arange(n, dtype=np.int64), traj.poses, lines, n, empty, None)
    if resolved == "kitti-indexed":
        frames = traj.frames
        assert frames is not None
        n_frames = len(frame_times) if frame_times is not None else int(frames[-1]) + 1
        bad = np.flatnonzero(frames >= n_frames)
        if bad.size:
            i = int(bad[0])
            raise FormatError(f"frame index {int(frames[i])} is outside the sequence (frames 0..{n_frames - 1} "
                              f"in {where_times})", path, int(lines[i]))
        return Keyframes(path, resolved, n_frames, frames, traj.poses, lines, n, empty, None)
    # tum / euroc-ns
    if frame_times is None:
        raise FormatError(f"{resolved} poses carry timestamps: the sequence's times.txt is needed to find their "
                          "frames (--times)", path)
    assert traj.stamps is not None
    assoc = associate_stamps(traj.stamps, frame_times, tolerance_s)
    out = np.flatnonzero(assoc.outside)
    if out.size:
        i = int(out[0])
        raise FormatError(f"timestamp {traj.stamps[i]:.9g} s is outside the sequence ({frame_times[0]:.9g} .. "
                          f"{frame_times[-1]:.9g} s in {where_times}): is this the trajectory of another "
                          f"sequence?", path, int(lines[i]))
    ok = assoc.matched
    frames = assoc.frames[ok]
    if frames.size > 1:
        dup = np.flatnonzero(np.diff(frames) == 0)
        if dup.size:
            j = int(np.flatnonzero(ok)[dup[0] + 1])
            k = int(np.flatnonzero(ok)[dup[0]])
            raise FormatError(f"timestamps of lines {int(lines[k])} and {int(lines[j])} both match frame "
                              f"{int(frames[dup[0]])} (within {tolerance_s} s): lower "
                              "trajectories.import.stamp_tolerance_s", path, int(lines[j]))
    return Keyframes(path, resolved, len(frame_times), frames, traj.poses[ok], lines[ok], n, lines[~ok],
                     float(np.max(assoc.residual_s[ok])) if ok.any() else None)


# ----------------------------------------------------------------------------------------------------------
# errors against ground truth
# ----------------------------------------------------------------------------------------------------------

def _kitti_metrics(gt: Trajectory, pred: Trajectory, quality: QualityParams) -> dict[str, Any]:
    """The evaluation module's KITTI metrics (kitti-odom-eval semantics) after 7-DoF alignment."""
    from motionhint.evaluation.odometry import evaluate_odometry

    return evaluate_odometry(gt, pred, align="7dof", segment_lengths=tuple(quality.metrics_segment_lengths),
                             step_size=quality.metrics_step_size).summary()


def segment_errors(result: ImportResult, gt: Trajectory, quality: QualityParams) -> dict[str, Any]:
    """t_err, r_err and ATE of every kept segment, each aligned on its own (7-DoF), and their length-weighted
    means (weights: ground-truth path length of each segment)."""
    if gt.frames is None:
        gt = Trajectory(gt.poses, np.arange(len(gt), dtype=np.int64))
    gt_index = {int(f): i for i, f in enumerate(gt.frames.tolist())}
    per: list[dict[str, Any]] = []
    for first, last in result.segments:
        sel = (result.frames >= first) & (result.frames <= last)
        frames = result.frames[sel]
        have = np.asarray([int(f) in gt_index for f in frames.tolist()])
        frames = frames[have]
        entry: dict[str, Any] = {"frames": [int(first), int(last)]}
        if len(frames) < 3:
            entry["skipped"] = "fewer than 3 frames with ground truth"
            per.append(entry)
            continue
        g = gt.poses[[gt_index[int(f)] for f in frames.tolist()]]
        p = result.poses[sel][have]
        entry["length_m"] = segment_path_length(g)
        try:
            m = _kitti_metrics(Trajectory(g.copy(), frames.copy()), Trajectory(p.copy(), frames.copy()), quality)
        except MotionHintError as e:
            entry["skipped"] = e.reason
            per.append(entry)
            continue
        for key in ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg", "scale", "n_segments"):
            if key in m:
                v = m[key]
                if key == "n_segments":
                    entry[key] = int(v)
                else:
                    entry[key] = None if v is None or not np.isfinite(float(v)) else float(v)
        per.append(entry)
    out: dict[str, Any] = {"align": "7dof per segment", "per_segment": per}
    out.update(combine_segment_metrics([s for s in per if "skipped" not in s]))
    return out


# ----------------------------------------------------------------------------------------------------------
# one file
# ----------------------------------------------------------------------------------------------------------

@dataclasses.dataclass
class FileImport:
    keyframes: Keyframes
    result: ImportResult
    report: dict[str, Any]

    def trajectory(self) -> Trajectory:
        return Trajectory(self.result.poses, self.result.frames)


def _median(x: float | None) -> float | None:
    return None if x is None else float(x)


def import_file(path: str | Path, fmt: str, frame_times: np.ndarray | None, params: ImportParams,
                min_segment_frames: int, times_path: str | Path | None = None) -> FileImport:
    """Associate, segment and interpolate one trajectory file; the report holds the figures of
    ``report.json`` (without errors and the quality decision, which the caller adds)."""
    kf = read_keyframes(path, fmt, frame_times, params.stamp_tolerance_s, times_path)
    res = import_poses(kf.frames, kf.poses, kf.n_frames, params, min_segment_frames, frame_times)
    dropped = []
    for d in res.dropped_segments:
        a, b = d["keyframes"]
        dropped.append({"frames": d["frames"], "lines": [int(kf.lines[a]), int(kf.lines[b])],
                        "reason": d["reason"]})
    report: dict[str, Any] = {
        "file": str(kf.path),
        "format": kf.fmt,
        "frames": kf.n_frames,
        "input_poses": kf.n_input,
        "keyframes": res.keyframes,
        "unmatched_stamps": int(len(kf.unmatched_lines)),
        "unmatched_lines": [int(x) for x in kf.unmatched_lines[:_MAX_LISTED_LINES]],
        "max_stamp_residual_s": kf.max_residual_s,
        "frames_covered": res.frames_covered,
        "coverage": res.coverage,
        "segments": [[int(a), int(b)] for a, b in res.segments],
        "dropped_segments": dropped,
        "breaks": [b.as_dict() for b in res.breaks],
        "median_step": _median(res.median_step),
        "segment_median_steps": res.segment_median_steps,
    }
    return FileImport(kf, res, report)


# ----------------------------------------------------------------------------------------------------------
# datasets and SLAM executables
# ----------------------------------------------------------------------------------------------------------

def sequence_times(dataset: str | Path, seq: str) -> tuple[np.ndarray, Path]:
    """Frame times of ``<dataset>/sequences/<seq>/times.txt`` (checked against the images where present)."""
    from motionhint.kitti import KittiOdometry, read_times

    ds = KittiOdometry(dataset)
    sequence = ds.sequence(seq, validate=False)
    path = sequence.path / "times.txt"
    if sequence.image_dir(2).is_dir():
        return sequence.times, path
    return read_times(path), path


def _ground_truth(dataset: str | Path, seq: str) -> tuple[Trajectory | None, str | None, Path | None]:
    """(poses, "ground_truth" | "diagnostic", file) of a sequence, or (None, None, None)."""
    from motionhint.kitti import KittiOdometry

    ds = KittiOdometry(dataset)
    gt = ds.ground_truth(seq)
    if gt is not None:
        return gt, "ground_truth", ds.pose_path(seq)
    diag = Path(dataset) / "diagnostics" / "poses" / f"{seq}.txt"
    if diag.is_file():
        return read_trajectory(diag, "kitti"), "diagnostic", diag
    return None, None, None


def _resolve_executable(exe: str) -> str:
    if os.sep in exe or (os.altsep and os.altsep in exe):
        p = Path(exe).resolve()
        if not p.is_file():
            raise MotionHintError("SLAM executable not found", p)
        if not os.access(p, os.X_OK):
            raise MotionHintError("SLAM executable is not executable (chmod +x)", p)
        return str(p)
    found = shutil.which(exe)
    if found is None:
        raise MotionHintError(f"SLAM executable {exe!r} not found on PATH", "params.yaml")
    return found


def run_slam(run_params: RunParams, dataset: str | Path, seq: str, dest: Path,
             where: str = "run") -> dict[str, Any]:
    """Run the SLAM executable on one sequence in a fresh temporary folder; copy its output to ``dest``.

    Returns ``{"seconds", "returncode", "log"}``; a non-zero exit, a timeout or a missing output raises
    MotionHintError naming the executable, the sequence and the end of its error output.
    """
    exe = _resolve_executable(run_params.executable)
    vocab = Path(run_params.vocabulary).resolve()
    settings = Path(run_params.settings_for(seq, where)).resolve()
    seq_dir = (Path(dataset) / "sequences" / seq).resolve()
    for what, p in (("vocabulary", vocab), ("settings file", settings)):
        if not p.is_file():
            raise MotionHintError(f"{what} not found ({where})", p)
    if not seq_dir.is_dir():
        raise DatasetError(f"sequence {seq} not found", seq_dir)
    argv = [exe, str(vocab), str(settings), str(seq_dir)]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"slam-{seq}-") as work:
        try:
            proc = subprocess.run(argv, cwd=work, capture_output=True, text=True, errors="replace",
                                  timeout=run_params.timeout_s, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise MotionHintError(f"SLAM run on sequence {seq} exceeded timeout_s={run_params.timeout_s:g} "
                                  f"({where})", exe) from None
        log = f"$ {' '.join(argv)}\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}"
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
            raise MotionHintError(f"SLAM run on sequence {seq} failed with exit status {proc.returncode}"
                                  + (f": {tail}" if tail else ""), exe)
        produced = Path(work) / run_params.output
        if not produced.is_file():
            raise MotionHintError(f"SLAM run on sequence {seq} wrote no {run_params.output} in its working folder",
                                  exe)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(produced, dest)
    return {"seconds": time.perf_counter() - t0, "returncode": proc.returncode, "log": log}


# ----------------------------------------------------------------------------------------------------------
# a whole source
# ----------------------------------------------------------------------------------------------------------

def _decide(entry: dict[str, Any], result: ImportResult | None, tp: TrajectoriesParams, source: str,
            seq: str, missing: bool = False) -> QualityDecision:
    errs = entry.get("errors") or {}
    is_gt = errs.get("ground_truth") == "ground_truth"
    return quality_gate(result, tp.quality, source, seq, n_stamps=int(entry.get("input_poses", 0))
                                 if entry.get("format") in ("tum", "euroc-ns") else 0,
                                 n_unmatched=int(entry.get("unmatched_stamps", 0)),
                                 t_err_pct=errs.get("t_err_pct"), t_err_is_ground_truth=is_gt, missing=missing)


def import_source(tp: TrajectoriesParams, name: str, out_root: str | Path | None = None,
                  log: Callable[[str], None] = print) -> dict[str, Any]:
    """Import every sequence of source ``name``; write ``<out_root>/<name>/`` atomically; return the report.

    Kept sequences get ``NN.txt`` (kitti-indexed: frame index + 3x4, every frame of their kept segments) and
    an entry in ``segments.json``; every sequence, kept or dropped, has its figures and the reason in
    ``report.json``. Raises (leaving the old folder, if any, untouched) on bad input, or when fewer than
    ``quality.min_kept_sequences`` sequences are kept.
    """
    src = tp.source(name)
    where = f"trajectories.sources.{name}"
    out_root = Path(tp.out if out_root is None else out_root)
    t_start = time.perf_counter()
    sequences: dict[str, Any] = {}
    segments: dict[str, list[list[int]]] = {}
    with atomic_dir(out_root / name) as tmp:
        for seq in src.sequences:
            frame_times, times_path = sequence_times(src.dataset, seq)
            if src.run is not None and src.run.engine not in ("executable", "simulated"):
                from motionhint.slam import ENGINE_OUTPUT, run_engine

                out_dir = tmp / "raw" / seq
                info = run_engine(src.run.engine, tp.orbslam3, src.dataset, seq, out_dir, src.path,
                                  f"{name}/{seq}", log)
                traj_path = out_dir / ENGINE_OUTPUT
                produced_by = {"engine": src.run.engine, "seconds": info["seconds"],
                               "frames_per_second": info["frames_per_second"],
                               "frames_with_pose": info["frames_with_pose"], "tracked_share": info["tracked_share"],
                               "maps": info["maps"], "keyframes": info["keyframes"],
                               "losses": info.get("losses"), "relocalisations": info.get("relocalisations"),
                               "frames_per_state": info["frames_per_state"],
                               "vocabulary_sha256": info["vocabulary_sha256"],
                               "run_json": str(Path("raw") / seq / "run.json")}
            elif src.run is not None and src.run.engine == "executable":
                traj_path = tmp / "raw" / src.file_for(seq)
                info = run_slam(src.run, src.dataset, seq, traj_path, f"{where}.run")
                log_path = traj_path.parent / f"{Path(src.file_for(seq)).name}.log"
                log_path.write_text(info["log"], encoding="utf-8")
                produced_by = {"executable": src.run.executable, "seconds": info["seconds"]}
            else:                                       # a user's files, or the simulated engine's
                traj_path = Path(src.path) / src.file_for(seq)
                produced_by = None
            entry: dict[str, Any]
            if not traj_path.is_file() or len(_data_lines(traj_path)) == 0:
                why = "file not found" if not traj_path.is_file() else "no poses in the file"
                if not tp.quality.allow_missing and not traj_path.is_file():
                    raise FormatError(f"trajectory file of sequence {seq} not found (source {name}; set "
                                      "trajectories.quality.allow_missing to drop such sequences instead)",
                                      traj_path)
                entry = {"file": str(traj_path), "frames": int(len(frame_times)), "frames_covered": 0,
                         "coverage": 0.0, "keyframes": 0, "segments": [], "input_poses": 0,
                         "unmatched_stamps": 0, "median_step": None}
                decision = QualityDecision(False, [f"{why}: {traj_path}"] + (
                    [f"excluded by trajectories.quality.exclude ({e!r})"]
                    if (e := is_excluded(tp.quality.exclude, name, seq)) else []))
                result = None
            else:
                fmt = "tum" if produced_by is not None and "engine" in produced_by else src.format
                fi = import_file(traj_path, fmt, frame_times, tp.import_, tp.quality.min_segment_frames,
                                 times_path)
                entry, result = fi.report, fi.result
                gt, kind, gt_path = _ground_truth(src.dataset, seq)
                if gt is not None and result.segments:
                    errs = segment_errors(result, gt, tp.quality)
                    errs["ground_truth"] = kind
                    errs["ground_truth_file"] = str(gt_path)
                    if kind == "diagnostic":
                        errs["note"] = _DIAGNOSTIC_NOTE
                    entry["errors"] = errs
                else:
                    entry["errors"] = None
                decision = _decide(entry, result, tp, name, seq)
            if produced_by is not None:
                entry["produced_by"] = produced_by
            entry["kept"] = decision.kept
            entry["reason"] = decision.reason
            entry["reasons"] = decision.reasons
            sequences[seq] = entry
            if decision.kept and result is not None:
                write_trajectory(tmp / f"{seq}.txt", Trajectory(result.poses, result.frames), "kitti-indexed")
                segments[seq] = [[int(a), int(b)] for a, b in result.segments]
                log(f"{name}/{seq}: kept: {entry['frames_covered']}/{entry['frames']} frames "
                    f"({entry['coverage']:.1%}) in {len(result.segments)} segment(s)"
                    + errors_text(entry.get("errors")))
            else:
                log(f"{name}/{seq}: dropped: {decision.reason}")
        kept = [s for s, e in sequences.items() if e["kept"]]
        dropped = {s: e["reason"] for s, e in sequences.items() if not e["kept"]}
        n_all = sum(int(e.get("frames", 0)) for e in sequences.values())
        n_kept = sum(int(e.get("frames_covered", 0)) for e in sequences.values() if e["kept"])
        totals: dict[str, Any] = {"frames": n_all, "frames_in_kept_segments": n_kept,
                                  "share_in_kept_segments": n_kept / n_all if n_all else 0.0}
        runs = [e["produced_by"] for e in sequences.values() if "tracked_share" in (e.get("produced_by") or {})]
        if runs:
            n_tracked = sum(int(r["frames_with_pose"]) for r in runs)
            totals.update({"frames_tracked": n_tracked, "tracked_share": n_tracked / n_all if n_all else 0.0,
                           "maps": sum(int(r["maps"]) for r in runs),
                           "slam_seconds": sum(float(r["seconds"]) for r in runs)})
        log(f"{name}: {n_kept}/{n_all} frames ({totals['share_in_kept_segments']:.1%}) in kept segments"
            + (f"; {totals['frames_tracked']} tracked by the SLAM in {totals['maps']} map(s)" if runs else ""))
        report = {
            "source": name,
            "path": src.path,
            "pattern": src.pattern,
            "format": src.format,
            "dataset": src.dataset,
            "kept": kept,
            "dropped": dropped,
            "sequences": sequences,
            "totals": totals,
            "params": {"import": dataclasses.asdict(tp.import_), "quality": dataclasses.asdict(tp.quality)},
            "seconds": time.perf_counter() - t_start,
        }
        if len(kept) < tp.quality.min_kept_sequences:
            raise MotionHintError(f"source {name}: {len(kept)} sequence(s) kept, fewer than "
                                  f"trajectories.quality.min_kept_sequences={tp.quality.min_kept_sequences}; "
                                  "dropped: " + "; ".join(f"{s}: {r}" for s, r in dropped.items()), "params.yaml")
        write_json(tmp / "segments.json", segments)
        write_json(tmp / "report.json", report)
    return report


def errors_text(errs: dict[str, Any] | None) -> str:
    if not errs or errs.get("t_err_pct") is None and errs.get("ate_m") is None:
        return ""
    label = "diagnostic " if errs.get("ground_truth") == "diagnostic" else ""
    parts = []
    if errs.get("t_err_pct") is not None:
        parts.append(f"t_err {errs['t_err_pct']:.2f}%")
    if errs.get("r_err_deg_per_100m") is not None:
        parts.append(f"r_err {errs['r_err_deg_per_100m']:.2f} deg/100m")
    if errs.get("ate_m") is not None:
        parts.append(f"ATE {errs['ate_m']:.3f}")
    return f"; {label}errors (7-DoF per segment): " + ", ".join(parts)


def source_metrics(report: dict[str, Any]) -> dict[str, Any]:
    """The figures of a source report as flat MLflow metrics."""
    out: dict[str, Any] = {"kept_sequences": len(report["kept"]), "dropped_sequences": len(report["dropped"]),
                           "seconds": report["seconds"]}
    out.update({f"total_{k}": v for k, v in (report.get("totals") or {}).items()})
    for seq, e in report["sequences"].items():
        m = {k: e.get(k) for k in ("coverage", "frames_covered", "keyframes", "unmatched_stamps", "median_step")}
        m["segments"] = len(e.get("segments") or [])
        m["kept"] = 1.0 if e["kept"] else 0.0
        errs = e.get("errors") or {}
        prefix = "diag_" if errs.get("ground_truth") == "diagnostic" else ""
        for k in ("t_err_pct", "r_err_deg_per_100m", "ate_m"):
            if errs.get(k) is not None:
                m[prefix + k] = errs[k]
        out[seq] = {k: v for k, v in m.items() if v is not None}
    return out


# ----------------------------------------------------------------------------------------------------------
# the CLI
# ----------------------------------------------------------------------------------------------------------

README_SECTION = "README.md, section 'Use your own SLAM trajectories'"
