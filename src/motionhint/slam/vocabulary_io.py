"""The I/O edge of the orb_vocabulary stage: ORB descriptors of training frames -> ``ORBvoc.txt``.

:func:`build_from_dataset` reads every ``frame_step``-th ``image_2`` frame of the listed (training)
sequences, extracts ORB descriptors with the engine's extractor settings for that image size (OpenCV's ORB,
the same rBRIEF descriptor ORB-SLAM computes), builds the tree (:mod:`motionhint.slam.vocabulary`) and writes
``<vocabulary_dir>/ORBvoc.txt`` and ``vocabulary.json`` atomically (as one folder). Where
``trajectories.orbslam3.vocabulary`` names the official file, or no sequence is listed, nothing is built and
``vocabulary.json`` says why (the engine then loads the official file, or a source using it stops with what
to set).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from motionhint.errors import DatasetError, MotionHintError
from motionhint.fileio import atomic_dir, atomic_path, write_json
from motionhint.slam.params import VOCABULARY_FILE, VOCABULARY_INFO, Orbslam3Params

_MARGIN = 31 - 19            # ORB's border (31) less ORB-SLAM's (19): pad so that features reach 19 px from the edge

__all__ = ["extract_descriptors", "build_from_dataset", "write_vocabulary", "read_vocabulary"]


def extract_descriptors(dataset: str | Path, sequences: list[str], frame_step: int, p: Orbslam3Params,
                        log: Callable[[str], None] = print) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """(descriptors [N, 32] uint8, image ids [N], frames read per sequence)."""
    import cv2

    from motionhint.kitti import KittiOdometry
    from motionhint.slam.orbslam3 import extractor_settings

    ds = KittiOdometry(dataset)
    descs, ids, per_seq = [], [], {}
    image = 0
    for seq in sequences:
        s = ds.sequence(seq)
        h, w = s.image_size
        ex = extractor_settings(p.orb, h, w)
        # like ORB-SLAM's extractor, features up to 19 pixels from the border: the image is mirrored outwards
        # (reflect-101) by that margin, keypoints outside the image proper are left out
        orb = cv2.ORB_create(nfeatures=int(ex["n_features"]), scaleFactor=float(ex["scale_factor"]),
                             nlevels=int(ex["n_levels"]), edgeThreshold=31, patchSize=31,
                             fastThreshold=int(ex["ini_th_fast"]))
        frames = range(0, s.num_frames, frame_step)
        for i in frames:
            path = s.image_path(i)
            sys.audit("motionhint.read", str(path))     # OpenCV reads without Python's open (motionhint.stage)
            g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if g is None:
                raise DatasetError("cannot read image (missing, unreadable or corrupt)", path)
            if g.shape[0] < p.orb.min_level_pixels:
                # too small for ORB's 31-pixel patches (the smoke profile's 32x96 frames): enlarged first
                f = p.orb.min_level_pixels / g.shape[0]
                g = cv2.resize(g, (int(round(g.shape[1] * f)), p.orb.min_level_pixels), interpolation=cv2.INTER_LINEAR)
            padded = cv2.copyMakeBorder(g, _MARGIN, _MARGIN, _MARGIN, _MARGIN, cv2.BORDER_REFLECT_101)
            orb.setFastThreshold(int(ex["ini_th_fast"]))
            kp, d = orb.detectAndCompute(padded, None)
            if len(kp) < int(ex["n_features"]) // 4:       # ORB-SLAM retries a poor cell with minThFAST
                orb.setFastThreshold(int(ex["min_th_fast"]))
                kp, d = orb.detectAndCompute(padded, None)
            if d is not None and len(d):
                xy = np.array([k.pt for k in kp]) - _MARGIN
                inside = ((xy[:, 0] >= 0) & (xy[:, 0] < g.shape[1]) & (xy[:, 1] >= 0) & (xy[:, 1] < g.shape[0]))
                d = d[inside]
            if d is not None and len(d):
                descs.append(d)
                ids.append(np.full(len(d), image, dtype=np.int64))
            image += 1
        per_seq[seq] = len(frames)
        log(f"orb_vocabulary: {seq}: {len(frames)} frames")
    if not descs:
        raise MotionHintError("no ORB features in the vocabulary's frames", dataset)
    return np.concatenate(descs), np.concatenate(ids), per_seq


def write_vocabulary(path: str | Path, voc: Any) -> None:
    """DBoW2 text, atomically, without a trailing newline."""
    from motionhint.slam.vocabulary import to_text

    with atomic_path(path) as tmp:
        tmp.write_text(to_text(voc), encoding="ascii")


def read_vocabulary(path: str | Path) -> Any:
    """A DBoW2 text vocabulary; a bad line raises MotionHintError naming the file and the line."""
    from motionhint.errors import FormatError
    from motionhint.slam.vocabulary import VocabularyFormatError, from_text

    try:
        return from_text(Path(path).read_text(encoding="ascii"))
    except VocabularyFormatError as e:
        raise FormatError(e.reason, path, e.line) from None
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"cannot read the vocabulary ({e})", path) from None


def build_from_dataset(p: Orbslam3Params, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The orb_vocabulary stage's work; returns vocabulary.json's content."""
    from motionhint.slam.orbslam3 import file_sha256
    from motionhint.slam.vocabulary import build_vocabulary

    b = p.build
    out = Path(p.vocabulary_dir)
    info: dict[str, Any] = {"built": False, "params": {"k": b.k, "L": b.L, "seed": b.seed, "frame_step": b.frame_step,
                                                       "sequences": list(b.sequences), "dataset": b.dataset,
                                                       "max_iterations": b.max_iterations}}
    if p.vocabulary:
        if not Path(p.vocabulary).is_file():
            raise MotionHintError("trajectories.orbslam3.vocabulary: file not found", p.vocabulary)
        info.update(reason="trajectories.orbslam3.vocabulary names the vocabulary to use", vocabulary=p.vocabulary,
                    vocabulary_sha256=file_sha256(p.vocabulary))
    elif not b.sequences:
        info.update(reason="trajectories.orbslam3.build.sequences is empty: nothing to build (no source of this "
                           "profile runs the orbslam3 engine)")
    with atomic_dir(out) as tmp:
        if not info.get("reason"):
            t0 = time.perf_counter()
            D, ids, per_seq = extract_descriptors(b.dataset, b.sequences, b.frame_step, p, log)
            t1 = time.perf_counter()
            voc = build_vocabulary(D, ids, k=b.k, L=b.L, seed=b.seed, max_iterations=b.max_iterations)
            t2 = time.perf_counter()
            write_vocabulary(tmp / VOCABULARY_FILE, voc)
            info.update(built=True, vocabulary=str(out / VOCABULARY_FILE),
                        vocabulary_sha256=file_sha256(tmp / VOCABULARY_FILE), descriptors=int(len(D)),
                        images=int(ids.max()) + 1, frames_per_sequence=per_seq, nodes=voc.n_nodes,
                        words=voc.n_words, extract_seconds=t1 - t0, build_seconds=t2 - t1)
            log(f"orb_vocabulary: {voc.n_words} words ({voc.n_nodes} nodes, k={b.k}, L={b.L}) from {len(D)} "
                f"descriptors of {info['images']} frames in {t2 - t1:.1f} s")
        else:
            log(f"orb_vocabulary: nothing built: {info['reason']}")
        write_json(tmp / VOCABULARY_INFO, info)
    return info
