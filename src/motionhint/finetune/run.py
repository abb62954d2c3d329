"""One fine-tune from loaded objects: the Pose Manager filled (or read), then the shared trainer with
:class:`~motionhint.finetune.objective.MotionHint` as its loss hook (the stage adds the file edges)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from motionhint.finetune.fill import FillConfig, make_fill, read_fill
from motionhint.finetune.objective import MotionHint
from motionhint.finetune.options import AblationConfig, FinetuneConfig
from motionhint.finetune.pose_manager import PoseManager

__all__ = ["FinetuneResult", "run_finetune"]


@dataclass
class FinetuneResult:
    history: dict[str, Any]          # per-step curves of the objective (MotionHint.history) + MLRA events
    summary: dict[str, Any]          # means, final MLRA weights, fill statistics, timings
    train_history: dict[str, Any]    # what the shared trainer returned


def run_finetune(system: Any, dataset: Any, ablation: AblationConfig, cfg: FinetuneConfig, seed: int, *,
                 ppnet: Any = None, centralize: Any = True, gt_poses: Mapping[int, np.ndarray] | None = None,
                 out_dir: str | Path | None = None, resume_dir: str | Path | None = None, device: Any = "cpu",
                 tracker: Any = None, progress: bool = True, fill_dir: str | Path | None = None,
                 fill_expect: Mapping[str, Any] | None = None) -> FinetuneResult:
    """Fine-tune a loaded (pre-trained) ``system`` on ``dataset`` as row ``ablation`` prescribes.

    The Pose Manager is filled by one pass of the system before training (not for the baseline), then the
    shared trainer runs with :class:`~motionhint.finetune.objective.MotionHint` as loss hook, step callback and
    resumable extra state. ``out_dir`` receives what the trainer writes (the native checkpoint and
    ``train_history.json``). ``fill_dir``: the output of stage ``fill@<system>``
    (:func:`~motionhint.finetune.fill.write_fill`), read with :func:`read_fill`, which checks it against
    ``fill_expect`` (:func:`~motionhint.finetune.fill.fill_identity`); without it (tests, notebooks) the Pose
    Manager is filled here by :func:`make_fill`. The stages always pass the folder: DVC knows when it is stale.
    """
    import torch

    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.trainer import train

    device = torch.device(device) if not isinstance(device, torch.device) else device
    t0 = time.perf_counter()
    side = int(getattr(dataset, "side", 2))
    pm = PoseManager.for_dataset(dataset) if ablation.motion_loss else None
    fill_stats: dict[str, Any] | None = None
    system.to(device)
    if pm is not None:
        seed_everything(seed)
        if fill_dir is not None:
            fill_stats = read_fill(fill_dir, pm, fill_expect)
        else:
            fill_stats = make_fill(pm, system, dataset, FillConfig(cfg.fill, cfg.predict_batch), device)
    if ppnet is not None:
        ppnet.cpu()          # tiny: on the CPU it costs less than the kernel launches it would need on a GPU
    train_cfg = cfg.train_config(seed, baseline=not ablation.motion_loss)
    from motionhint.ssmvo.distributed import dist_info
    from motionhint.ssmvo.sampling import EpochBatchSampler

    info = dist_info()
    steps_per_epoch = EpochBatchSampler(len(dataset), train_cfg.batch_size, seed, info.world_size, info.rank,
                                        train_cfg.max_steps_per_epoch).steps_per_epoch
    mh = MotionHint(ablation, pm, cfg.make_mlra(ablation),
                    ppnet=ppnet if ablation.label_source == "ppnet" else None, centralize=centralize,
                    gt_poses=gt_poses, side=side, unlabelled=cfg.unlabelled, steps_per_epoch=steps_per_epoch,
                    motion_convention=cfg.motion_convention)
    t1 = time.perf_counter()
    train_history = train(system, dataset, train_cfg, out_dir=out_dir, resume_dir=resume_dir,
                          device=device, tracker=tracker, loss_hook=mh.loss_hook, step_callback=mh.step_callback,
                          progress=progress, extra_state=mh)
    t2 = time.perf_counter()
    history = {k: list(v) for k, v in mh.history.items()}
    history["mlra_events"] = list(mh.mlra.history)
    summary = mh.summary()
    summary.update(fill=fill_stats, fill_seconds=t1 - t0, train_seconds=t2 - t1,
                   global_step=int(train_history.get("global_step", 0)),
                   samples_per_step=train_cfg.batch_size, unlabelled=cfg.unlabelled)
    return FinetuneResult(history=history, summary=summary, train_history=train_history)
