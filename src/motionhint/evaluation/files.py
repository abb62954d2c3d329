"""The evaluate stage's files: a model folder's predictions in, the plots folder out (the records themselves:
motionhint.evaluation.records, pure).

A model folder holds ``trajectories/NN.txt`` (KITTI, every frame; written by the pretrain / finetune stages) and,
optionally, ``depth/NN.npz`` (``depth``: float16 ``[N, H, W]`` predicted depth at the network resolution,
``frames``: ``[N]`` distinct frame indices). The plots folder gets ``trajectory_NN.csv`` (source, frame, x, z of
the aligned ground truth and prediction), ``trajectory_NN.png`` (x-z view) and ``segment_errors.csv``.
With several seeds (the model folder's ``seeds.json``, :mod:`motionhint.seeds`) every seed's folder is evaluated;
the plots folder holds the first seed's plots and a ``seed-<s>/`` folder of each other seed's.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from motionhint.errors import DatasetError, FormatError, MotionHintError

log = logging.getLogger(__name__)


def read_prediction(path: Path) -> Any:
    """A predicted trajectory with frame indices (KITTI format: 12 numbers a line, or frame index + 12)."""
    from motionhint.trajectory import read_trajectory

    if not path.is_file():
        raise FormatError("predicted trajectory not found (the pretrain / finetune stage writes it)", path)
    traj = read_trajectory(path, "auto")
    if traj.frames is None:
        raise FormatError("predicted trajectory has timestamps but no frame indices (expected KITTI format)", path)
    return traj


def load_depth_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(depth [N, H, W], frames [N] int64)`` of a model's ``depth/NN.npz``, checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("depth", "frames") if k not in z.files]
            if missing:
                raise FormatError(f"missing array(s) {', '.join(missing)} (has {', '.join(z.files) or 'none'})", path)
            depth, frames = z["depth"], z["frames"]
    except (OSError, ValueError) as e:
        raise FormatError(f"cannot read the depth archive: {e}", path) from None
    if depth.ndim != 3:
        raise FormatError(f"'depth' must be [N, H, W], got shape {list(depth.shape)}", path)
    if frames.shape != (depth.shape[0],) or frames.dtype.kind not in "iu":
        raise FormatError(f"'frames' must be {depth.shape[0]} integers, got {frames.dtype} {list(frames.shape)}",
                          path)
    if len(np.unique(frames)) != len(frames):
        raise FormatError("'frames' lists a frame more than once", path)
    return depth, frames.astype(np.int64)


def evaluate_depth(npz: Path, sequence: Any, depth_cfg: Any) -> dict[str, Any] | None:
    """Depth metrics of one sequence's predictions, or None when the dataset has no depth for them."""
    from motionhint.evaluation.records import depth_summary

    depth, frames = load_depth_npz(npz)
    n = sequence.num_frames
    bad = frames[(frames < 0) | (frames >= n)]
    if bad.size:
        raise FormatError(f"frame {int(bad[0])} is outside the sequence (0..{n - 1})", npz)
    images = ((f, pred, sequence.load_depth(f)) for pred, f in zip(depth, frames.tolist()))
    try:
        return depth_summary(images, depth_cfg)
    except MotionHintError as e:
        raise FormatError(e.reason, npz) from None


def evaluate_sequence(dataset: Any, model_dir: Path, seq: str, cfg: Any, name: str) -> tuple[Any, dict[str, Any]]:
    """``(odometry result, summary)`` of one test sequence of a model folder; the summary has ``depth`` where the
    folder has depth predictions and the dataset ground-truth depth for them. A prediction that covers only part
    of the ground truth is evaluated on the common frames (kitti-odom-eval does so) and said in a warning."""
    from motionhint.evaluation.odometry import evaluate_odometry

    pred_path = model_dir / "trajectories" / f"{seq}.txt"
    pred = read_prediction(pred_path)
    gt = dataset.ground_truth(seq)
    if gt is None:
        raise DatasetError(f"no ground-truth poses for test sequence {seq}", dataset.pose_path(seq))
    try:
        res = evaluate_odometry(gt, pred, cfg.align, cfg.segment_lengths, cfg.step_size)
    except MotionHintError as e:
        raise MotionHintError(f"cannot evaluate against {dataset.pose_path(seq)}: {e}", pred_path) from None
    summary = res.summary()
    if res.partial:
        log.warning("warning: %s %s: %s: %s", name, seq, pred_path, res.coverage_note())
    npz = model_dir / "depth" / f"{seq}.npz"
    if npz.is_file():
        d = evaluate_depth(npz, dataset.sequence(seq), cfg.depth)
        if d is not None:
            summary["depth"] = d
    return res, summary


def write_plots(folder: Path, name: str, align: str, results: dict[str, Any], summaries: dict[str, dict[str, Any]]) \
        -> None:
    """The plots of one evaluation into ``folder`` (a temporary folder of motionhint.fileio.atomic_dir)."""
    from motionhint.evaluation.records import segment_errors_csv, trajectory_csv, trajectory_title
    from motionhint.plots import save_figure, trajectory_figure

    for seq, res in results.items():
        (folder / f"trajectory_{seq}.csv").write_text(trajectory_csv(res), encoding="utf-8")
        title = trajectory_title(name, seq, align, summaries[seq])
        save_figure(trajectory_figure(res.gt, res.pred, title), folder / f"trajectory_{seq}.png")
    (folder / "segment_errors.csv").write_text(segment_errors_csv(summaries), encoding="utf-8")
