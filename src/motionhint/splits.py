"""Sample lists in MonoDepth2's split format, and the camera matrices of ``dataset.intrinsics``.

A split file (MonoDepth2's ``splits/odom/train_files.txt``, the list the MotionHint authors train on) has one
training sample a line: ``<folder> <frame> <side>``, the folder the KITTI odometry sequence number (``8``, read
as ``int``, as MonoDepth2's ``KITTIOdomDataset`` formats it with ``{:02d}``), the frame the target frame's index
and the side ``l`` (camera 2, ``image_2``) or ``r`` (camera 3, ``image_3``), MonoDepth2's ``side_map``. Frames
the file does not list (MonoDepth2's ``val_files.txt``, the sequence ends) are not trained on.

:func:`read_split_file` is strict: a line that is not three fields, a folder or frame that is not a
non-negative integer, a side other than ``l`` / ``r``, a duplicate line or an empty file raise
:class:`SplitFormatError` naming the file and the line.

Intrinsics (``dataset.intrinsics``): ``calib`` is the sequence's own ``calib.txt`` (P2 for camera 2, P3 for
camera 3, scaled to the training size: SC-SfMLearner's ``kitti_odom_loader``); ``monodepth2`` is MonoDepth2's
one fixed normalised K for every KITTI sequence and both cameras (fx 0.58, fy 1.92, cx = cy = 0.5, scaled by
the training width and height: ``datasets/kitti_dataset.py`` and ``mono_dataset.py``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from motionhint.errors import DatasetError, FormatError

__all__ = ["SplitFormatError", "SplitFile", "read_split_file", "SIDES", "SIDE_LETTERS", "INTRINSICS",
           "MONODEPTH2_K", "monodepth2_intrinsics", "intrinsics_mode"]

SIDES = {"l": 2, "r": 3}            # MonoDepth2's side_map for the odometry layout
SIDE_LETTERS = {v: k for k, v in SIDES.items()}
INTRINSICS = ("calib", "monodepth2")
# MonoDepth2's KITTIDataset.K, normalised by the image size (row 0 by the width, row 1 by the height)
MONODEPTH2_K = ((0.58, 0.0, 0.5), (0.0, 1.92, 0.5), (0.0, 0.0, 1.0))


class SplitFormatError(DatasetError, FormatError):
    """A malformed split file (MonoDepth2's ``<folder> <frame> <side>`` lines)."""


@dataclass(frozen=True)
class SplitFile:
    """The samples of one split file, in file order: ``sequence``, ``frame`` and ``side`` (2 or 3) ``[M]``
    int64 arrays, the 1-based ``line`` each came from, the file's ``path`` and the ``digest`` of its bytes."""

    path: Path
    sequence: np.ndarray
    frame: np.ndarray
    side: np.ndarray
    line: np.ndarray
    digest: str

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    def stores(self) -> list[tuple[int, int]]:
        """The ``(sequence, side)`` pairs the file lists, sorted."""
        return sorted({(int(s), int(c)) for s, c in zip(self.sequence, self.side)})

    def counts(self) -> dict[str, int]:
        """Samples per side letter (``{"l": ..., "r": ...}``)."""
        return {k: int((self.side == v).sum()) for k, v in SIDES.items()}


def read_split_file(path: str | Path) -> SplitFile:
    """Parse a MonoDepth2 split file (see the module notes); raise :class:`SplitFormatError` on a bad line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("split file not found", path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SplitFormatError(f"not a text file ({e.reason} at byte {e.start})", path) from None
    rows: list[tuple[int, int, int, int]] = []
    seen: dict[tuple[int, int, int], int] = {}
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()                        # the final newline
    for lineno, line in enumerate(lines, 1):
        s = line.rstrip("\r")
        toks = s.split()
        if len(toks) != 3:
            what = "an empty line" if not toks else f"{len(toks)} field{'s' if len(toks) != 1 else ''}"
            raise SplitFormatError(f"expected '<folder> <frame> <side>' (3 fields), got {what}: {s[:60]!r}",
                                   path, lineno)
        folder, frame, side = toks
        if not folder.isdigit():
            raise SplitFormatError(f"folder {folder!r} is not a KITTI odometry sequence number", path, lineno)
        if not frame.isdigit():
            raise SplitFormatError(f"frame {frame!r} is not a non-negative integer", path, lineno)
        if side not in SIDES:
            raise SplitFormatError(f"side {side!r} must be 'l' (image_2) or 'r' (image_3)", path, lineno)
        key = (int(folder), int(frame), SIDES[side])
        if key in seen:
            raise SplitFormatError(f"sample '{s.strip()}' listed twice (first on line {seen[key]})", path, lineno)
        seen[key] = lineno
        rows.append((*key, lineno))
    if not rows:
        raise SplitFormatError("no samples (expected '<folder> <frame> <side>' lines)", path)
    a = np.asarray(rows, dtype=np.int64)
    return SplitFile(path=path, sequence=a[:, 0].copy(), frame=a[:, 1].copy(), side=a[:, 2].copy(),
                     line=a[:, 3].copy(), digest=hashlib.sha256(raw).hexdigest()[:12])


def monodepth2_intrinsics(height: int, width: int) -> np.ndarray:
    """MonoDepth2's fixed K at ``(height, width)``: row 0 of :data:`MONODEPTH2_K` times the width, row 1 times
    the height (``mono_dataset.py``: ``K[0, :] *= width``, ``K[1, :] *= height`` at scale 0)."""
    K = np.array(MONODEPTH2_K, dtype=np.float64)
    K[0] *= float(width)
    K[1] *= float(height)
    return K


def intrinsics_mode(setting: str | Mapping[str, str] | None, system: str | None) -> str:
    """The intrinsics of ``system`` under ``dataset.intrinsics``: one mode for every system, or a mapping
    ``{system: mode}`` (a system it does not name: ``calib``); None (not set): ``calib``."""
    if setting is None:
        return "calib"
    if isinstance(setting, str):
        mode = setting
    else:
        mode = setting.get(str(system), "calib") if system is not None else "calib"
    if mode not in INTRINSICS:
        raise ValueError(f"intrinsics must be one of {', '.join(INTRINSICS)}, got {mode!r}")
    return mode
