"""Reading PPnet's training poses (I/O edge): ground-truth sequences and imported trajectories as
:class:`~motionhint.ppnet.windows.Segment` lists.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from motionhint.errors import DatasetError, FormatError
from motionhint.ppnet.params import SetupEntry
from motionhint.ppnet.windows import Segment

logger = logging.getLogger(__name__)

__all__ = ["GROUND_TRUTH", "load_segments"]

GROUND_TRUTH = "ground_truth"


def _ground_truth_segments(dataset_root: Path, sequences: Sequence[str], skipped: list[str]) -> list[Segment]:
    """Ground-truth poses of ``sequences``: ``KittiOdometry(root).ground_truth(NN)``.

    A root with ``poses/`` but no ``sequences/`` (poses only, e.g. the KITTI ground-truth download) is
    enough for PPnet: its ``poses/NN.txt`` are read directly.
    """
    from motionhint.kitti import KittiOdometry
    from motionhint.trajectory import read_trajectory

    poses_only = (dataset_root / "poses").is_dir() and not (dataset_root / "sequences").is_dir()
    kitti = None if poses_only else KittiOdometry(dataset_root)
    out = []
    for seq in sequences:
        if kitti is not None:
            traj = kitti.ground_truth(seq)
        else:
            path = dataset_root / "poses" / f"{seq}.txt"
            traj = read_trajectory(path, "kitti") if path.is_file() else None
        if traj is None:
            msg = f"{GROUND_TRUTH}/{seq}: no ground-truth poses under {dataset_root}; sequence skipped"
            logger.warning("warning: %s", msg)
            skipped.append(msg)
            continue
        out.append(Segment(f"{GROUND_TRUTH}/{seq}", seq, np.asarray(traj.poses, dtype=np.float64), 0))
    return out


def _read_segments_json(path: Path) -> dict[str, list[tuple[int, int]]]:
    from motionhint.fileio import read_json

    data = read_json(path)
    if not isinstance(data, dict):
        raise FormatError("expected a mapping of sequence -> [[first, last], ...]", path)
    out: dict[str, list[tuple[int, int]]] = {}
    for seq, spans in data.items():
        if not isinstance(spans, list):
            raise FormatError(f"sequence {seq!r}: expected a list of [first, last] pairs", path)
        pairs = []
        for i, span in enumerate(spans):
            ok = (isinstance(span, list) and len(span) == 2
                  and all(isinstance(v, int) and not isinstance(v, bool) for v in span) and 0 <= span[0] <= span[1])
            if not ok:
                raise FormatError(f"sequence {seq!r}, segment {i}: expected [first, last] with "
                                  f"0 <= first <= last, got {span!r}", path)
            pairs.append((span[0], span[1]))
        pairs.sort()
        for (a0, a1), (b0, b1) in zip(pairs, pairs[1:]):
            if b0 <= a1:
                raise FormatError(f"sequence {seq!r}: segments [{a0}, {a1}] and [{b0}, {b1}] overlap", path)
        out[str(seq)] = pairs
    return out


def _imported_segments(root: Path, source: str, sequences: Sequence[str], skipped: list[str]) -> list[Segment]:
    from motionhint.trajectory import read_trajectory

    src = root / source
    seg_path = src / "segments.json"
    if not src.is_dir():
        raise DatasetError(f"no imported trajectories for source '{source}' (run the import stage)", src)
    spans = _read_segments_json(seg_path)
    out = []
    for seq in sequences:
        path = src / f"{seq}.txt"
        if seq not in spans or not path.exists():
            why = "not in segments.json" if seq not in spans else f"{path.name} missing"
            msg = f"{source}/{seq}: {why} (dropped by the quality gate?); sequence skipped"
            logger.warning("warning: %s", msg)
            skipped.append(msg)
            continue
        traj = read_trajectory(path, fmt="kitti-indexed")
        frames = np.asarray(traj.frames, dtype=np.int64)
        poses = np.asarray(traj.poses, dtype=np.float64)
        index = {int(f): i for i, f in enumerate(frames)}
        for k, (first, last) in enumerate(spans[seq]):
            rows = [index.get(f) for f in range(first, last + 1)]
            missing = [f for f, r in zip(range(first, last + 1), rows) if r is None]
            if missing:
                raise DatasetError(f"segment [{first}, {last}] of sequence {seq} (segments.json) lacks frame "
                                   f"{missing[0]}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""),
                                   path)
            out.append(Segment(f"{source}/{seq}#{k}", seq, poses[np.asarray(rows)], first))
    return out


def load_segments(setup: Sequence[SetupEntry], dataset_root: str | Path,
                  trajectories_root: str | Path = "data/trajectories") -> tuple[list[Segment], list[str]]:
    """The training segments of a variant's setup, and the messages of the sequences skipped.

    ``ground_truth`` reads ``KittiOdometry(dataset_root).ground_truth(NN)`` (a whole sequence is one
    segment); any other source reads ``<trajectories_root>/<source>/NN.txt`` (kitti-indexed) cut into the
    inclusive frame ranges of ``segments.json``. Sequences missing from a source are skipped with a warning.
    """
    skipped: list[str] = []
    segments: list[Segment] = []
    for entry in setup:
        if entry.source == GROUND_TRUTH:
            segments += _ground_truth_segments(Path(dataset_root), entry.sequences, skipped)
        else:
            segments += _imported_segments(Path(trajectories_root), entry.source, entry.sequences, skipped)
    return segments, skipped
