"""What the pretrain stage (``pretrain@<system>``) writes of a trained system, beside the trainer's own files.

- ``models/pretrain/<system>/``: the system's native checkpoint files and ``train_history.json`` (the trainer),
  ``trajectories/NN.txt`` (KITTI format, every frame) and ``depth/NN.npz`` (``depth`` float16 [N, H, W],
  ``frames``) of the test sequences (:func:`write_test_predictions`);
- ``metrics/pretrain/<system>.json`` (:func:`pretrain_metrics`): final losses, throughput, the median predicted
  step on the training sequences (``median_step_m``) beside the ground truth's (``gt_median_step_m``), depth
  metrics of the test sequences where the dataset has depth.

With ``pretrain.<system>.init_from`` the system starts from that published checkpoint folder and trains
``pretrain.common.init_epochs`` epochs when that is set (:func:`motionhint.ssmvo.train_params.load_pretrain_settings`;
the paper profile: 0, so the stage only converts the published weights to the native layout, unchanged, and
evaluates them; ``imported: true`` in the metrics). The resume state lives in ``models/.resume/pretrain-<system>/``
(outside DVC's outputs, which DVC deletes before a run) and is removed after success.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from motionhint.fileio import atomic_open
from motionhint.ssmvo import inference
from motionhint.trajectory import write_trajectory

__all__ = ["write_test_predictions", "pretrain_metrics"]


def write_test_predictions(system: Any, kitti: Any, sequences: Sequence[str], folder: Path, st: Any,
                           device: Any) -> dict[str, dict[str, Any]]:
    """Every frame's pose and depth of each test sequence into ``folder`` (``trajectories/``, ``depth/``); returns
    the depth metrics of the sequences that have ground-truth depth."""
    depth_metrics = {}
    for seq_name in sequences:
        seq = kitti.sequence(seq_name)
        traj = inference.predict_trajectory(system, seq, st.height, st.width, st.inference_batch_size, device)
        write_trajectory(folder / "trajectories" / f"{seq_name}.txt", traj, "kitti")
        depth = inference.predict_depth_sequence(system, seq, st.height, st.width, st.inference_batch_size, device)
        (folder / "depth").mkdir(exist_ok=True)
        with atomic_open(folder / "depth" / f"{seq_name}.npz", "wb") as fh:
            np.savez_compressed(fh, depth=depth, frames=np.arange(len(depth), dtype=np.int64))
        m = inference.sequence_depth_metrics(depth, seq)
        if m is not None:
            depth_metrics[seq_name] = m
    return depth_metrics


def pretrain_metrics(name: str, st: Any, history: dict[str, Any], train_samples: int, world_size: int,
                     train_s: float, scale: dict[str, Any], depth_metrics: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``metrics/pretrain/<system>.json`` from the trainer's history, the settings (``st``: a
    :class:`~motionhint.ssmvo.train_params.PretrainSettings`), the step scale and the test depth metrics."""
    epochs = history["epochs"]
    timed = [e for e in epochs if e.get("samples_per_s")]
    seconds = sum(e["seconds"] for e in timed)
    samples = sum(e["samples_per_s"] * e["seconds"] for e in timed)
    final = history.get("final", {})
    metrics = {
        "system": name,
        "height": st.height,
        "width": st.width,
        "epochs": st.train.epochs,
        "steps": history.get("global_step", 0),
        "train_samples": train_samples,
        "batch_size": st.train.batch_size,
        "world_size": world_size,
        "final_loss": final.get("loss"),
        "final_terms": {k: v for k, v in final.items()
                        if k not in ("epoch", "lr", "steps", "loss", "seconds", "samples_per_s",
                                     "skipped_batches")},
        "first_epoch_loss": epochs[0]["loss"] if epochs else None,
        "throughput_samples_per_s": (samples / seconds) if seconds > 0 else None,
        "train_seconds": train_s,
        "init_from": st.init_from or None,
        "imported": bool(st.init_from) and history.get("global_step", 0) == 0,
        **scale,
    }
    if depth_metrics:
        keys = [k for k in next(iter(depth_metrics.values())) if k != "n_images"]
        metrics["depth"] = {"per_sequence": depth_metrics,
                            "mean": {k: float(np.mean([m[k] for m in depth_metrics.values()])) for k in keys}}
    return metrics
