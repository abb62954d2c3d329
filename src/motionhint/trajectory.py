"""Trajectories and their file formats.

A :class:`Trajectory` is a sequence of 4x4 float64 camera-to-world poses with optional frame indices
and timestamps. The readers are strict: every problem is a :class:`motionhint.errors.FormatError` that
names the file, the line and what is wrong (``poses.txt:17: expected 12 numbers, got 11``).

Formats (``fmt``):

``kitti``          12 numbers a line: the 3x4 pose ``[R | t]`` row-major; frame k is the k-th pose line.
``kitti-indexed``  13 numbers a line: a frame index, then the 3x4 pose (kitti-odom-eval reads this too).
``tum``            ``timestamp tx ty tz qx qy qz qw`` (seconds; ORB-SLAM2's ``SaveKeyFrameTrajectoryTUM``).
``euroc-ns``       ``timestamp_ns tx ty tz qx qy qz qw`` separated by spaces or commas (ORB-SLAM3's EuRoC
                   output); timestamps are converted to seconds (float64, so about 0.1 us of resolution
                   remains for epoch-based nanosecond stamps).
``auto``           detected from the first data line (:func:`detect_format`).

Blank lines and lines starting with ``#`` are ignored in every format. Rotation matrices must be
orthonormal within :data:`ROTATION_TOL` and quaternions must have a norm within :data:`QUAT_NORM_TOL`
of 1 (quaternions are then normalised). Timestamps and frame indices must increase strictly.

Writers keep full precision (shortest round-trip ``repr`` of each float), so reading back what was
written gives the same numbers; ``tum`` and ``euroc-ns`` store the rotation as a quaternion, which is
exact for orthonormal rotations only.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

import numpy as np

from motionhint import geometry
from motionhint.errors import FormatError
from motionhint.fileio import atomic_open

__all__ = ["Trajectory", "read_trajectory", "write_trajectory", "detect_format", "FORMATS",
           "ROTATION_TOL", "QUAT_NORM_TOL"]

FORMATS = ("kitti", "kitti-indexed", "tum", "euroc-ns")

# max |R^T R - I| accepted in a pose file. Measured on the real files: the KITTI ground truth
# (7 significant digits, poses/00-10) reaches 2.8e-7 and ORB-SLAM2's stereo KITTI output (float32
# rotations printed with 9 digits) 8.2e-7; rounding every entry of an exact rotation to 7 significant
# digits can give at most about 1.5e-6. 1e-5 keeps a margin of more than 6x over that bound and still
# rejects anything that is not a rotation matrix printed with fewer than ~5 digits.
ROTATION_TOL = 1e-5
# | |q| - 1 | accepted for a quaternion: a unit quaternion printed with 7 significant digits (ORB-SLAM2)
# is off by about 1e-7; anything beyond 1e-4 is not a unit quaternion.
QUAT_NORM_TOL = 1e-4
# A first column above this value in an 8-column file is a nanosecond timestamp (euroc-ns).
NS_THRESHOLD = 1e12

_NCOLS = {"kitti": 12, "kitti-indexed": 13, "tum": 8, "euroc-ns": 8}
_SPLIT_COMMA = re.compile(r"[,\s]+")


# --------------------------------------------------------------------------------------------------------------
# Trajectory
# --------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(eq=False, repr=False)
class Trajectory:
    """Camera-to-world poses ``[N, 4, 4]`` float64, optional frame indices ``[N]`` int64 and timestamps
    ``[N]`` float64 seconds. ``[N, 3, 4]`` poses are completed to 4x4. (No ``==``: compare the arrays.)"""

    poses: np.ndarray
    frames: np.ndarray | None = None
    stamps: np.ndarray | None = None

    def __post_init__(self) -> None:
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim == 3 and poses.shape[1:] == (3, 4):
            poses = geometry.to_homogeneous(poses)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"Trajectory.poses: expected shape [N, 4, 4], got {list(poses.shape)}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("Trajectory.poses: non-finite values")
        n = poses.shape[0]
        self.poses = poses
        if self.frames is not None:
            f = np.asarray(self.frames)
            if f.shape != (n,):
                raise ValueError(f"Trajectory.frames: expected shape [{n}], got {list(f.shape)}")
            if f.dtype.kind == "f":
                if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
                    raise ValueError("Trajectory.frames: frame indices must be integers")
            elif f.dtype.kind not in "iu" and n > 0:
                raise ValueError(f"Trajectory.frames: expected integers, got dtype {f.dtype}")
            self.frames = f.astype(np.int64)
        if self.stamps is not None:
            s = np.asarray(self.stamps, dtype=np.float64)
            if s.shape != (n,):
                raise ValueError(f"Trajectory.stamps: expected shape [{n}], got {list(s.shape)}")
            if not np.all(np.isfinite(s)):
                raise ValueError("Trajectory.stamps: non-finite values")
            self.stamps = s

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    def __repr__(self) -> str:
        parts = [f"{len(self)} poses"]
        if self.frames is not None and len(self):
            parts.append(f"frames {int(self.frames[0])}..{int(self.frames[-1])}")
        if self.stamps is not None and len(self):
            parts.append(f"stamps {self.stamps[0]:.6f}..{self.stamps[-1]:.6f} s")
        return f"Trajectory({', '.join(parts)})"

    @property
    def positions(self) -> np.ndarray:
        """Camera centres in the world frame, ``[N, 3]``."""
        return self.poses[:, :3, 3].copy()

    @property
    def rotations(self) -> np.ndarray:
        """Camera-to-world rotations, ``[N, 3, 3]``."""
        return self.poses[:, :3, :3].copy()

    def subset(self, sel: Any) -> "Trajectory":
        """A new trajectory of the selected poses: a boolean mask of length N, integer indices or a slice."""
        if isinstance(sel, slice):
            idx = np.arange(len(self))[sel]
        else:
            sel = np.asarray(sel)
            if sel.dtype == bool:
                if sel.shape != (len(self),):
                    raise ValueError(f"Trajectory.subset: mask of shape {list(sel.shape)} for {len(self)} poses")
                idx = np.flatnonzero(sel)
            elif sel.dtype.kind in "iu" or sel.size == 0:
                idx = sel.astype(np.int64).reshape(-1)
            else:
                raise ValueError(f"Trajectory.subset: expected a mask, indices or a slice, got dtype {sel.dtype}")
        return Trajectory(self.poses[idx].copy(),
                          None if self.frames is None else self.frames[idx].copy(),
                          None if self.stamps is None else self.stamps[idx].copy())

    def copy(self) -> "Trajectory":
        return Trajectory(self.poses.copy(),
                          None if self.frames is None else self.frames.copy(),
                          None if self.stamps is None else self.stamps.copy())

    def step_lengths(self) -> np.ndarray:
        """Distances between consecutive positions, ``[N-1]``."""
        p = self.poses[:, :3, 3]
        return np.linalg.norm(np.diff(p, axis=0), axis=1)

    def cumulative_distances(self) -> np.ndarray:
        """Distance travelled up to each pose, ``[N]`` (0 at the first pose)."""
        return np.concatenate([np.zeros(min(len(self), 1)), np.cumsum(self.step_lengths())])

    def path_length(self) -> float:
        """Total distance travelled (0 for fewer than 2 poses)."""
        return float(np.sum(self.step_lengths()))

    def relative_poses(self) -> np.ndarray:
        """Motions ``rel_k = inv(G_{k-1}) @ G_k``, ``[N-1, 4, 4]``."""
        return geometry.absolute_to_relative(self.poses)


# --------------------------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------------------------

def _read_lines(path: Path) -> list[str]:
    if not path.exists():
        raise FormatError("file not found", path)
    if path.is_dir():
        raise FormatError("is a folder, expected a trajectory file", path)
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise FormatError("not a text file (invalid UTF-8)", path) from None


def _is_data(line: str) -> bool:
    s = line.strip()
    return bool(s) and not s.startswith("#")


def _tokens(line: str, fmt: str) -> list[str]:
    s = line.strip()
    if fmt == "euroc-ns":
        return [t for t in _SPLIT_COMMA.split(s) if t]
    return s.split()


def detect_format(path: str | Path) -> str:
    """The format of a trajectory file from its first data line: 12 numbers -> ``kitti``, 13 ->
    ``kitti-indexed``, 8 -> ``tum``, or ``euroc-ns`` when the first number exceeds 1e12 (nanoseconds)."""
    path = Path(path)
    for lineno, line in enumerate(_read_lines(path), 1):
        if not _is_data(line):
            continue
        toks = [t for t in _SPLIT_COMMA.split(line.strip()) if t]
        n = len(toks)
        if n == 12:
            return "kitti"
        if n == 13:
            return "kitti-indexed"
        if n == 8:
            try:
                first = float(toks[0])
            except ValueError:
                raise FormatError(f"cannot detect the format: first column is not a number: {toks[0]!r}",
                                  path, lineno) from None
            return "euroc-ns" if first > NS_THRESHOLD else "tum"
        raise FormatError(f"cannot detect the format: the first data line has {n} numbers "
                          "(expected 12 for kitti, 13 for kitti-indexed, 8 for tum or euroc-ns)", path, lineno)
    raise FormatError("empty file: no poses", path)


def _parse_numbers(path: Path, lines: list[str], fmt: str) -> tuple[np.ndarray, np.ndarray]:
    """Numbers of every data line ``[M, ncols]`` and their 1-based line numbers ``[M]``."""
    ncols = _NCOLS[fmt]
    rows: list[list[float]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(lines, 1):
        if not _is_data(line):
            continue
        toks = _tokens(line, fmt)
        if len(toks) != ncols:
            raise FormatError(f"expected {ncols} numbers, got {len(toks)}", path, lineno)
        try:
            if "_" in line:
                raise ValueError
            vals = [float(t) for t in toks]
        except ValueError:
            for col, t in enumerate(toks, 1):
                try:
                    if "_" in t:
                        raise ValueError
                    float(t)
                except ValueError:
                    raise FormatError(f"column {col}: not a number: {t!r}", path, lineno) from None
            raise  # pragma: no cover - unreachable: some token failed above
        rows.append(vals)
        linenos.append(lineno)
    if not rows:
        raise FormatError("empty file: no poses", path)
    data = np.asarray(rows, dtype=np.float64)
    lines_arr = np.asarray(linenos, dtype=np.int64)
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise FormatError(f"column {c + 1}: non-finite value {_tokens(lines[lines_arr[r] - 1], fmt)[c]!r}",
                          path, int(lines_arr[r]))
    return data, lines_arr


def _check_rotations(path: Path, R: np.ndarray, linenos: np.ndarray, tol: float) -> None:
    err = geometry.orthonormality_error(R)
    bad = np.flatnonzero(err > tol)
    if bad.size:
        i = bad[0]
        raise FormatError(f"rotation is not orthonormal (max |R^T R - I| = {err[i]:.3g} > {tol:g})",
                          path, int(linenos[i]))
    det = np.linalg.det(R)
    bad = np.flatnonzero(det < 0)
    if bad.size:
        i = bad[0]
        raise FormatError(f"rotation is a reflection (determinant {det[i]:.6g})", path, int(linenos[i]))


def _check_increasing(path: Path, values: np.ndarray, linenos: np.ndarray, what: str) -> None:
    if values.size < 2:
        return
    d = np.diff(values)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = bad[0] + 1
        kind = "duplicate" if d[i - 1] == 0 else "decreasing"
        raise FormatError(f"{kind} {what}: {values[i]:.17g} after {values[i - 1]:.17g} "
                          f"(line {int(linenos[i - 1])}); {what}s must increase strictly",
                          path, int(linenos[i]))


def _ns_value(tok: str) -> int | float:
    """A nanosecond timestamp token: an exact int where it is written as one, else a float."""
    try:
        return int(tok)
    except ValueError:
        return float(tok)


def read_trajectory(path: str | Path, fmt: str = "auto", *, rotation_tol: float = ROTATION_TOL,
                    quat_norm_tol: float = QUAT_NORM_TOL) -> Trajectory:
    """Read a trajectory file (see the module docstring for the formats).

    ``kitti`` gives ``frames = 0..N-1``; ``kitti-indexed`` the file's indices; ``tum`` and ``euroc-ns``
    give ``stamps`` in seconds and ``frames = None``. Raises FormatError on any problem.
    """
    path = Path(path)
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt not in _NCOLS:
        raise ValueError(f"read_trajectory: unknown format {fmt!r} (expected auto or one of {', '.join(FORMATS)})")
    lines = _read_lines(path)
    data, linenos = _parse_numbers(path, lines, fmt)
    n = data.shape[0]

    if fmt in ("kitti", "kitti-indexed"):
        off = 1 if fmt == "kitti-indexed" else 0
        P = data[:, off:off + 12].reshape(n, 3, 4)
        _check_rotations(path, P[:, :, :3], linenos, rotation_tol)
        frames = np.arange(n, dtype=np.int64)
        if off:
            idx = data[:, 0]
            bad = np.flatnonzero((idx != np.round(idx)) | (idx < 0) | (np.abs(idx) > 2 ** 53))
            if bad.size:
                i = bad[0]
                tok = _tokens(lines[linenos[i] - 1], fmt)[0]
                raise FormatError(f"column 1: frame index must be a non-negative integer, got {tok!r}",
                                  path, int(linenos[i]))
            _check_increasing(path, idx, linenos, "frame index")
            frames = idx.astype(np.int64)
        return Trajectory(geometry.to_homogeneous(P), frames=frames, stamps=None)

    # tum / euroc-ns
    if fmt == "euroc-ns":
        # nanosecond stamps beyond 2^53 are not exact in float64: compare them as integers where they are
        ns = [_ns_value(_tokens(lines[k - 1], fmt)[0]) for k in linenos.tolist()]
        for i in range(1, len(ns)):
            if ns[i] <= ns[i - 1]:
                kind = "duplicate" if ns[i] == ns[i - 1] else "decreasing"
                raise FormatError(f"{kind} timestamp: {ns[i]} after {ns[i - 1]} (line {int(linenos[i - 1])}); "
                                  "timestamps must increase strictly", path, int(linenos[i]))
        stamps = np.array([float(v) * 1e-9 if isinstance(v, float) else v / 10 ** 9 for v in ns])
    else:
        stamps = data[:, 0].copy()
        _check_increasing(path, stamps, linenos, "timestamp")
    q = data[:, 4:8]
    qn = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(qn - 1.0) > quat_norm_tol)
    if bad.size:
        i = bad[0]
        raise FormatError(f"quaternion (qx qy qz qw) has norm {qn[i]:.6g}, expected 1 (within {quat_norm_tol:g})",
                          path, int(linenos[i]))
    poses = geometry.make_se3(geometry.quat_to_matrix(q), data[:, 1:4])
    return Trajectory(poses, frames=None, stamps=stamps)


# --------------------------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------------------------

def _fmt_row(values: list[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_trajectory(path: str | Path, traj: Trajectory, fmt: str) -> None:
    """Write ``traj`` atomically in ``fmt`` (one of :data:`FORMATS`) with full float precision.

    ``kitti`` needs ``frames`` to be absent or ``0..N-1`` (use ``kitti-indexed`` otherwise);
    ``kitti-indexed`` uses ``frames`` (``0..N-1`` when absent); ``tum`` and ``euroc-ns`` need ``stamps``
    (``euroc-ns`` writes integer nanoseconds, ``round(stamp * 1e9)``).
    """
    if fmt not in _NCOLS:
        raise ValueError(f"write_trajectory: unknown format {fmt!r} (expected one of {', '.join(FORMATS)})")
    n = len(traj)
    out: list[str] = []
    if fmt in ("kitti", "kitti-indexed"):
        P = traj.poses[:, :3, :].reshape(n, 12).tolist()
        if fmt == "kitti":
            if traj.frames is not None and not np.array_equal(traj.frames, np.arange(n)):
                raise ValueError("write_trajectory: kitti format implies frames 0..N-1; "
                                 "this trajectory has other frame indices (use kitti-indexed)")
            out = [_fmt_row(row) for row in P]
        else:
            frames = np.arange(n) if traj.frames is None else traj.frames
            if n > 1 and np.any(np.diff(frames) <= 0):
                raise ValueError("write_trajectory: frame indices must increase strictly")
            out = [f"{int(f)} {_fmt_row(row)}" for f, row in zip(frames.tolist(), P)]
    else:
        if traj.stamps is None:
            raise ValueError(f"write_trajectory: {fmt} format needs timestamps (Trajectory.stamps)")
        if n > 1 and np.any(np.diff(traj.stamps) <= 0):
            raise ValueError("write_trajectory: timestamps must increase strictly")
        q = geometry.matrix_to_quat(traj.poses[:, :3, :3]).tolist()
        t = traj.poses[:, :3, 3].tolist()
        if fmt == "tum":
            st = traj.stamps.tolist()
            out = [f"{st[i]!r} {_fmt_row(t[i])} {_fmt_row(q[i])}" for i in range(n)]
        else:
            ns = [int(round(s * 1e9)) for s in traj.stamps.tolist()]
            if n > 1 and any(b <= a for a, b in zip(ns, ns[1:])):
                raise ValueError("write_trajectory: timestamps closer than 1 ns cannot be written as euroc-ns")
            out = [f"{ns[i]} {_fmt_row(t[i])} {_fmt_row(q[i])}" for i in range(n)]
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(out))
        if out:
            fh.write("\n")
