"""The KITTI odometry layout: images, calibration, timestamps, ground-truth poses, synthetic depth.

Layout under a dataset root::

    sequences/NN/image_2/NNNNNN.png   (or .jpg; image_0, image_1, image_3 for the other cameras)
    sequences/NN/calib.txt            "P0: 12 numbers" ... "P3: ...", "Tr: ..." (3x4, row-major)
    sequences/NN/times.txt            one timestamp (seconds) a line, KITTI writes "%e"
    sequences/NN/depth_2/NNNNNN.png   optional (the synthetic benchmark): uint16 millimetres, 0 = no depth
    poses/NN.txt                      ground truth, kitti format (00-10 for real KITTI)

Missing files and inconsistent content raise :class:`motionhint.errors.DatasetError`; a malformed
``calib.txt`` or ``times.txt`` raises :class:`DatasetFormatError`, which is both a DatasetError and a
FormatError, naming the file and line.
"""

from __future__ import annotations

import os
import re
import struct
import sys
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from motionhint.errors import DatasetError, FormatError
from motionhint.fileio import atomic_open
from motionhint.trajectory import Trajectory, read_trajectory

__all__ = ["KittiOdometry", "KittiSequence", "DatasetFormatError", "CALIB_KEYS", "read_calib", "read_times",
           "write_calib", "write_times", "write_image", "write_depth", "scale_intrinsics", "DEPTH_SCALE"]

CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")
DEPTH_SCALE = 1000.0          # depth PNG units per metre (millimetres)
IMAGE_EXTS = (".png", ".jpg")
_FRAME_FILE = re.compile(r"^(\d{6})\.(png|jpg)$")
_SEQ_NAME = re.compile(r"^\d{2}$")


class DatasetFormatError(DatasetError, FormatError):
    """A malformed file inside a dataset (calib.txt, times.txt, a depth image)."""


def _seq_name(name: str | int) -> str:
    if isinstance(name, (int, np.integer)):
        return f"{int(name):02d}"
    return str(name)


# --------------------------------------------------------------------------------------------------------------
# calib.txt and times.txt
# --------------------------------------------------------------------------------------------------------------

def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI odometry ``calib.txt``: ``{"P0".."P3", "Tr"}`` -> 3x4 float64 arrays (all five required)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("calibration file not found", path)
    calib: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        key, sep, rest = s.partition(":")
        key = key.strip()
        if not sep:
            raise DatasetFormatError(f"expected 'KEY: 12 numbers', got {s[:40]!r}", path, lineno)
        if key not in CALIB_KEYS:
            raise DatasetFormatError(f"unknown calibration key {key!r} (expected {', '.join(CALIB_KEYS)})",
                                     path, lineno)
        if key in calib:
            raise DatasetFormatError(f"duplicate calibration key {key!r}", path, lineno)
        toks = rest.split()
        if len(toks) != 12:
            raise DatasetFormatError(f"{key}: expected 12 numbers, got {len(toks)}", path, lineno)
        try:
            vals = np.array([float(t) for t in toks], dtype=np.float64)
        except ValueError:
            bad = next(t for t in toks if not _is_float(t))
            raise DatasetFormatError(f"{key}: not a number: {bad!r}", path, lineno) from None
        if not np.all(np.isfinite(vals)):
            raise DatasetFormatError(f"{key}: non-finite value", path, lineno)
        calib[key] = vals.reshape(3, 4)
    missing = [k for k in CALIB_KEYS if k not in calib]
    if missing:
        raise DatasetFormatError(f"missing calibration key(s) {', '.join(missing)}", path)
    for k in ("P0", "P1", "P2", "P3"):
        P = calib[k]
        if not (P[0, 0] > 0 and P[1, 1] > 0 and P[2, 2] != 0):
            raise DatasetFormatError(f"{k}: not a camera projection matrix (fx, fy must be > 0)", path)
    return calib


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def read_times(path: str | Path) -> np.ndarray:
    """Parse a KITTI ``times.txt``: one finite, strictly increasing timestamp (seconds) a line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("timestamps file not found", path)
    vals: list[float] = []
    linenos: list[int] = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        toks = s.split()
        if len(toks) != 1:
            raise DatasetFormatError(f"expected 1 number, got {len(toks)}", path, lineno)
        try:
            v = float(toks[0])
        except ValueError:
            raise DatasetFormatError(f"not a number: {toks[0]!r}", path, lineno) from None
        if not np.isfinite(v):
            raise DatasetFormatError(f"non-finite timestamp {toks[0]!r}", path, lineno)
        if vals and v <= vals[-1]:
            raise DatasetFormatError(f"timestamp {toks[0]} is not after the previous one "
                                     f"({vals[-1]:.9g} on line {linenos[-1]})", path, lineno)
        vals.append(v)
        linenos.append(lineno)
    if not vals:
        raise DatasetFormatError("empty timestamps file", path)
    return np.asarray(vals, dtype=np.float64)


def write_calib(path: str | Path, calib: dict[str, Any]) -> None:
    """Write a KITTI ``calib.txt`` atomically (keys in KITTI's order, ``%.12e`` like the originals).

    ``calib`` needs every key of :data:`CALIB_KEYS`, each a 3x4 (or 12-element) array.
    """
    unknown = sorted(set(calib) - set(CALIB_KEYS))
    missing = [k for k in CALIB_KEYS if k not in calib]
    if unknown or missing:
        raise ValueError(f"write_calib: keys must be {', '.join(CALIB_KEYS)} "
                         f"(missing {missing or 'none'}, unknown {unknown or 'none'})")
    lines = []
    for k in CALIB_KEYS:
        v = np.asarray(calib[k], dtype=np.float64).reshape(-1)
        if v.size != 12 or not np.all(np.isfinite(v)):
            raise ValueError(f"write_calib: {k} must be 12 finite numbers (a 3x4 matrix)")
        lines.append(f"{k}: " + " ".join(f"{x:.12e}" for x in v.tolist()))
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")


def write_times(path: str | Path, times: Iterable[float]) -> None:
    """Write a KITTI ``times.txt`` atomically, ``%e`` per line (``0.000000e+00``)."""
    t = np.asarray(list(times), dtype=np.float64).reshape(-1)
    if t.size == 0 or not np.all(np.isfinite(t)):
        raise ValueError("write_times: need at least one finite timestamp")
    text = [f"{x:e}" for x in t.tolist()]
    back = np.array([float(x) for x in text])
    if back.size > 1 and np.any(np.diff(back) <= 0):
        raise ValueError("write_times: timestamps must increase strictly at the file's precision (%e)")
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(text) + "\n")


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an HxWx3 uint8 RGB (or HxW grey) image atomically; the format follows the suffix (.png, .jpg)."""
    import cv2

    path = Path(path)
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"write_image: expected HxWx3 or HxW uint8, got {img.dtype} {list(img.shape)}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix or ".png", img)
    if not ok:
        raise ValueError(f"write_image: cannot encode {path.name}")
    with atomic_open(path, "wb") as fh:
        fh.write(buf.tobytes())


def write_depth(path: str | Path, depth_m: np.ndarray) -> None:
    """Write a depth map (metres, HxW; <= 0 or non-finite = no depth) as a uint16 millimetre PNG, atomically.

    Depths are rounded to the nearest millimetre; values beyond 65.535 m are stored as 0 (no depth).
    """
    import cv2

    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"write_depth: expected an HxW array, got {list(d.shape)}")
    mm = np.where(np.isfinite(d) & (d > 0), np.round(d * DEPTH_SCALE), 0.0)
    mm = np.where(mm > 65535, 0.0, mm).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm)
    if not ok:
        raise ValueError("write_depth: cannot encode")
    with atomic_open(path, "wb") as fh:
        fh.write(buf.tobytes())


def scale_intrinsics(K: np.ndarray, native_hw: tuple[int, int], height: int | None = None,
                     width: int | None = None) -> np.ndarray:
    """Scale a 3x3 K from the native image size to ``(height, width)`` (fx, cx by the width ratio; fy, cy
    by the height ratio), the resize convention of MonoDepth2 and SC-Depth."""
    h0, w0 = native_hw
    h = h0 if height is None else int(height)
    w = w0 if width is None else int(width)
    if h <= 0 or w <= 0:
        raise ValueError(f"scale_intrinsics: size must be positive, got {h}x{w}")
    S = np.diag([w / w0, h / h0, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


# --------------------------------------------------------------------------------------------------------------
# sequences
# --------------------------------------------------------------------------------------------------------------

def _png_size(path: Path) -> tuple[int, int] | None:
    """(h, w) from a PNG header, or None when the file is not a PNG."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(h), int(w)


class KittiSequence:
    """One sequence folder ``sequences/NN``.

    The constructor checks what exists: the image folder of camera 2 with frames ``000000..N-1`` without
    gaps, ``calib.txt`` (parsed), and ``times.txt`` with one line per image. ``validate=False`` defers every
    check to first use (for partly written folders).
    """

    def __init__(self, path: str | Path, name: str | None = None, *, validate: bool = True):
        self.path = Path(path)
        self.name = name if name is not None else self.path.name
        if not self.path.is_dir():
            raise DatasetError("sequence folder not found", self.path)
        self._frames: dict[int, list[Path]] = {}
        self._calib: dict[str, np.ndarray] | None = None
        self._times: np.ndarray | None = None
        self._size: tuple[int, int] | None = None
        if validate:
            self.validate()

    def __repr__(self) -> str:
        return f"KittiSequence({str(self.path)!r})"

    def validate(self) -> "KittiSequence":
        """Check images (camera 2), calib and times; raise DatasetError on the first problem."""
        _ = self.calib
        _ = self.times
        return self

    # --- images -----------------------------------------------------------------------------------------------
    def image_dir(self, side: int = 2) -> Path:
        return self.path / f"image_{int(side)}"

    def _index(self, side: int) -> list[Path]:
        if side in self._frames:
            return self._frames[side]
        if side not in (0, 1, 2, 3):
            raise ValueError(f"camera side must be 0, 1, 2 or 3, got {side}")
        d = self.image_dir(side)
        if not d.is_dir():
            raise DatasetError("image folder not found", d)
        found: dict[int, Path] = {}
        with os.scandir(d) as it:
            for e in it:
                m = _FRAME_FILE.match(e.name)
                if m is None:
                    continue
                k = int(m.group(1))
                if k in found:
                    raise DatasetError(f"frame {k:06d} exists both as {found[k].name} and {e.name}", d)
                found[k] = d / e.name
        if not found:
            raise DatasetError("no images (expected NNNNNN.png or NNNNNN.jpg)", d)
        n = max(found) + 1
        if len(found) != n:
            first_missing = next(k for k in range(n) if k not in found)
            raise DatasetError(f"image missing in the middle of the sequence: frames 0..{n - 1} expected, "
                               f"{len(found)} found", d / f"{first_missing:06d}.png")
        self._frames[side] = [found[k] for k in range(n)]
        return self._frames[side]

    @property
    def num_frames(self) -> int:
        """Number of frames (images of camera 2)."""
        return len(self._index(2))

    def num_frames_of(self, side: int) -> int:
        """Number of frames of camera ``side`` (its folder gap-free, like camera 2's)."""
        return len(self._index(int(side)))

    def image_path(self, i: int, side: int = 2) -> Path:
        files = self._index(int(side))
        if not 0 <= int(i) < len(files):
            raise DatasetError(f"frame {i} out of range (0..{len(files) - 1})", self.image_dir(side))
        return files[int(i)]

    def load_image(self, i: int, side: int = 2) -> np.ndarray:
        """Frame ``i`` as an HxWx3 uint8 RGB array."""
        import cv2

        p = self.image_path(i, side)
        sys.audit("motionhint.read", str(p))     # OpenCV reads without Python's open (motionhint.stage)
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError("cannot read image (missing, unreadable or corrupt)", p)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the native images of camera 2 (from the first frame)."""
        if self._size is None:
            p = self.image_path(0, 2)
            size = _png_size(p) if p.suffix == ".png" else None
            if size is None:
                size = self.load_image(0).shape[:2]
            self._size = (int(size[0]), int(size[1]))
        return self._size

    # --- calibration and time ---------------------------------------------------------------------------------
    @property
    def calib(self) -> dict[str, np.ndarray]:
        if self._calib is None:
            self._calib = read_calib(self.path / "calib.txt")
        return {k: v.copy() for k, v in self._calib.items()}

    @property
    def times(self) -> np.ndarray:
        """Timestamps in seconds, one per frame."""
        if self._times is None:
            p = self.path / "times.txt"
            t = read_times(p)
            n = self.num_frames
            if t.size != n:
                raise DatasetError(f"{t.size} timestamps for {n} images in {self.image_dir(2).name}", p)
            self._times = t
        return self._times.copy()

    def intrinsics(self, height: int | None = None, width: int | None = None, side: int = 2) -> np.ndarray:
        """3x3 K of camera ``side`` (from P2, or P0, P1, P3), scaled from the native image size to
        ``(height, width)``."""
        if int(side) not in (0, 1, 2, 3):
            raise ValueError(f"camera side must be 0, 1, 2 or 3, got {side}")
        K = self.calib[f"P{int(side)}"][:, :3]
        return scale_intrinsics(K, self.image_size, height, width)

    # --- depth ------------------------------------------------------------------------------------------------
    def depth_path(self, i: int) -> Path | None:
        p = self.path / "depth_2" / f"{int(i):06d}.png"
        return p if p.is_file() else None

    def load_depth(self, i: int) -> np.ndarray | None:
        """Depth of frame ``i`` in metres (float32, 0 = invalid), or None when the sequence has none."""
        import cv2

        p = self.depth_path(i)
        if p is None:
            return None
        sys.audit("motionhint.read", str(p))
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise DatasetError("cannot read depth image (unreadable or corrupt)", p)
        if d.dtype != np.uint16 or d.ndim != 2:
            raise DatasetFormatError(f"depth image must be single-channel uint16 millimetres, got {d.dtype} "
                                     f"with shape {list(d.shape)}", p)
        return d.astype(np.float32) / np.float32(DEPTH_SCALE)


class KittiOdometry:
    """A dataset root in KITTI odometry layout (``sequences/`` required, ``poses/`` optional)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError("dataset root not found", self.root)
        if not (self.root / "sequences").is_dir():
            raise DatasetError("not a KITTI odometry dataset: missing 'sequences' folder", self.root)

    def __repr__(self) -> str:
        return f"KittiOdometry({str(self.root)!r})"

    def sequences(self) -> list[str]:
        """Sorted names ("00", "01", ...) of the sequence folders present."""
        with os.scandir(self.root / "sequences") as it:
            return sorted(e.name for e in it if e.is_dir() and _SEQ_NAME.match(e.name))

    def sequence(self, name: str | int, *, validate: bool = True) -> KittiSequence:
        name = _seq_name(name)
        p = self.root / "sequences" / name
        if not p.is_dir():
            raise DatasetError(f"sequence {name} not found (present: {', '.join(self.sequences()) or 'none'})",
                               p)
        return KittiSequence(p, name, validate=validate)

    def pose_path(self, name: str | int) -> Path:
        return self.root / "poses" / f"{_seq_name(name)}.txt"

    def ground_truth(self, name: str | int) -> Trajectory | None:
        """Ground-truth poses of a sequence (kitti format, frames 0..N-1), or None when there are none."""
        p = self.pose_path(name)
        if not p.is_file():
            return None
        traj = read_trajectory(p, "kitti")
        images = self.root / "sequences" / _seq_name(name) / "image_2"
        if images.is_dir():
            n = KittiSequence(images.parent, _seq_name(name), validate=False).num_frames
            if n != len(traj):
                raise DatasetError(f"{len(traj)} poses for {n} images in {images}", p)
        return traj

