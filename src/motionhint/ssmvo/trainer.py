"""The one training loop of the SSM-VO systems: pre-training and MotionHint fine-tuning.

:func:`train` runs Adam over the system's trainable parameters with a step-decayed learning rate and
returns the history of the run. It is resumable bit for bit: everything that decides the numbers is a
function of ``(seed, epoch, step)``:

- the data order of epoch ``e`` is a permutation drawn from a generator seeded by ``(seed, e)``; a resumed
  epoch skips the batches it had already consumed;
- the augmentation of sample ``i`` in epoch ``e`` is seeded by ``(seed, e, i)`` (see :mod:`.data`), so it
  does not depend on the worker processes;
- the global torch generator (noise in the losses) is re-seeded from ``(seed, e, step, rank)`` before every
  step;
- the checkpoint ``<resume_dir>/last.pt`` holds the model, the optimizer, the learning-rate schedule, the
  position (epoch, step in epoch), the RNG states, the history, and the state of an optional
  ``extra_state`` object (the fine-tuner's Pose Manager and loss weights).

It is written after every epoch, every ``checkpoint_every`` steps, and when the process receives SIGTERM or
SIGINT (Ctrl-C, ``dvc queue kill``): the current step finishes, the state is saved, and
:class:`TrainingInterrupted` is raised (exit code 128 + the signal's number); running again resumes. Loader
workers ignore both signals (a signal sent to the whole process group must reach the trainer, not kill the
worker whose batch the last step needs). A checkpoint whose run does not match (another batch size, dataset
size, world size, other starting weights: another seed or ``init_from``, other library source, ...) is ignored
with a warning and the run starts afresh.

Hooks: ``loss_hook(batch, output, step) -> (total_loss, logs)`` replaces the default total (``output.loss``),
e.g. to add MotionHint's motion loss; ``step_callback(batch, output, step)`` runs after each optimizer step
(the Pose Manager update). ``step`` is the 0-based global step. A hook that returns ``None`` as the total
skips the batch: no ``zero_grad``, no backward pass, no ``optimizer.step()`` (Adam's moments do not move);
the step callback still runs, the global step still advances, the batch's loss is NaN in ``history["loss"]``
and it is counted in ``history["skipped_batches"]``, in each epoch's ``skipped_batches`` and in the logged
``skipped`` metric. Under DDP a batch is skipped when every rank skips it; a rank that skips alone takes part
in the gradient exchange with a zero loss.

Multi-process training: launched by ``torchrun`` (``WORLD_SIZE > 1``), :func:`train` joins the process
group (gloo on the CPU, NCCL on CUDA), wraps the whole System in ``DistributedDataParallel`` (so that
``System.forward`` is what DDP runs), gives every rank its own ``batch_size`` slice of each global batch of
the same deterministic permutation, averages logged losses over the ranks, and lets only rank 0 write
checkpoints, logs, progress bars and the final model.

The loop is this module (:func:`train`, its named steps in ``_Trainer``); what it draws on lives beside it:
:mod:`.train_params` (:class:`~.train_params.TrainConfig`, the ``pretrain`` section), :mod:`.sampling` (the data
order and the step seeds), :mod:`.distributed` (torchrun's ranks, the process group) and :mod:`.resume` (the
checkpoint, the RNG states, the run's fingerprint, the stop on SIGTERM / SIGINT).
"""

from __future__ import annotations

import collections
import gc
import logging
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from motionhint.config import to_dict
from motionhint.errors import CheckpointError, DatasetError, MotionHintError
from motionhint.fileio import write_json
from motionhint.optim import Adam
from motionhint.ssmvo.distributed import dist_info, init_distributed
from motionhint.ssmvo.resume import (CHECKPOINT_NAME, CHECKPOINT_VERSION, StopFlag, TrainingInterrupted,
                                     load_checkpoint, rng_state, run_fingerprint, save_checkpoint, set_rng_state)
from motionhint.ssmvo.sampling import EpochBatchSampler, step_seed
from motionhint.ssmvo.train_params import TrainConfig, lr_at

__all__ = ["train", "to_device", "disparity_image", "HISTORY_NAME"]

logger = logging.getLogger(__name__)

HISTORY_NAME = "train_history.json"


# --------------------------------------------------------------------------------------------------------------
# batch helpers
# --------------------------------------------------------------------------------------------------------------

def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """Tensors of a batch moved to ``device``; everything else kept."""
    nb = device.type == "cuda"
    return {k: (v.to(device, non_blocking=nb) if torch.is_tensor(v) else v) for k, v in batch.items()}


def disparity_image(disp: torch.Tensor) -> np.ndarray:
    """A ``[H, W]`` (or ``[1, H, W]``) disparity as an ``[H, W, 3]`` uint8 RGB image (magma, 95th percentile)."""
    import cv2

    d = disp.detach().float().cpu().reshape(disp.shape[-2], disp.shape[-1]).numpy()
    lo = float(d.min())
    hi = float(np.percentile(d, 95))
    if not math.isfinite(hi) or hi <= lo:
        hi = lo + 1e-6
    u8 = (np.clip((d - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------------------------

def _scalar(v: Any) -> float | None:
    if torch.is_tensor(v):
        if v.numel() != 1:
            return None
        return float(v.detach().float().cpu())
    if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
        return float(v)
    return None


def _resolve(device: Any) -> torch.device:
    from motionhint.runtime import resolve_device

    if device is None:
        return resolve_device("auto")
    if isinstance(device, torch.device):
        return device
    return resolve_device(str(device))


def _new_epoch_acc() -> dict[str, Any]:
    return {"steps": 0, "loss_sum": 0.0, "terms_sum": {}, "seconds": 0.0, "samples": 0, "skipped": 0}


class _Trainer:
    """One run of :func:`train`, in named steps: :meth:`set_up`, :meth:`resume`, :meth:`run_epoch` (each step
    :meth:`process_batch`, then :meth:`record_step`), :meth:`end_epoch`, :meth:`checkpoint` and :meth:`finish`.
    The attributes are the state they share (and the checkpoint holds)."""

    def __init__(self, system: torch.nn.Module, dataset: Any, cfg: TrainConfig, out_dir: str | Path | None,
                 resume_dir: str | Path | None, device: Any, tracker: Any, loss_hook: Any, step_callback: Any,
                 progress: bool, extra_state: Any):
        self.system, self.dataset, self.cfg = system, dataset, cfg
        self.out_dir, self.resume_dir, self.device, self.tracker = out_dir, resume_dir, device, tracker
        self.loss_hook, self.step_callback, self.progress, self.extra_state = (loss_hook, step_callback, progress,
                                                                               extra_state)
        self.log_keys: list[str] | None = None
        # tensors of the latest collectives stay referenced until the process group is gone: a gloo thread that
        # releases the last reference of a Python-owned tensor needs the GIL, which the group's destructor holds
        self.keep: collections.deque = collections.deque(maxlen=16)

    # -- set-up ------------------------------------------------------------------------------------------------
    def set_up(self) -> None:
        """Process group, seeds, the batch sampler, the optimizer, the run's fingerprint and an empty history."""
        import torch.distributed as dist

        from motionhint.runtime import seed_everything

        cfg = self.cfg
        self.info = info = dist_info()
        self.device, self.created_group = init_distributed(info, _resolve(self.device))
        seed_everything(cfg.seed)

        n = len(self.dataset)
        self.sampler = EpochBatchSampler(n, cfg.batch_size, cfg.seed, info.world_size, info.rank,
                                         cfg.max_steps_per_epoch)
        if self.sampler.steps_per_epoch < 1 and cfg.epochs > 0:
            raise DatasetError(f"the dataset has {n} samples, fewer than one batch of {cfg.batch_size} x "
                               f"{info.world_size} process(es)", getattr(self.dataset, "root", None))

        self.system.to(self.device)
        self.system.train()
        self.params = [p for p in self.system.parameters() if p.requires_grad]
        if not self.params:
            raise MotionHintError("the system has no trainable parameters")
        self.optimizer = Adam(self.params, lr=cfg.lr, betas=(0.9, 0.999), weight_decay=cfg.weight_decay)

        fingerprint = run_fingerprint(cfg, self.system, n, info.world_size)
        if info.distributed:      # every rank follows rank 0's weights (DDP broadcasts them), so its fingerprint
            shared = [fingerprint]
            dist.broadcast_object_list(shared, src=0)
            fingerprint = shared[0]
        self.fingerprint = fingerprint
        self.history: dict[str, Any] = {"loss": [], "logs": [], "epochs": [], "resumed_at": [],
                                        "world_size": info.world_size, "samples": n,
                                        "steps_per_epoch": self.sampler.steps_per_epoch, "skipped_batches": 0}
        self.start_epoch, self.start_step, self.global_step = 0, 0, 0
        self.acc = _new_epoch_acc()
        self.ckpt_path = Path(self.resume_dir) / CHECKPOINT_NAME if self.resume_dir is not None else None
        self.main = info.is_main

    def make_loader(self) -> None:
        """The model the steps run (DDP around the system under torchrun) and the data loader."""
        cfg, device = self.cfg, self.device
        self.model: torch.nn.Module = self.system
        if self.info.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.model = DDP(self.system, device_ids=[device.index] if device.type == "cuda" else None,
                             find_unused_parameters=True)

        if cfg.num_workers > 0:
            from motionhint.ssmvo.data import prepare_fork

            prepare_fork()
        self.loader = DataLoader(
            self.dataset, batch_sampler=self.sampler, num_workers=cfg.num_workers,
            pin_memory=device.type == "cuda", persistent_workers=cfg.num_workers > 0,
            worker_init_fn=_worker_init if cfg.num_workers > 0 else None,
            generator=torch.Generator().manual_seed(cfg.seed), prefetch_factor=2 if cfg.num_workers > 0 else None)

    def close_loader(self) -> None:
        """Stop persistent workers now rather than at garbage collection."""
        it = getattr(self.loader, "_iterator", None)
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()
        del self.loader

    # -- checkpoint and resume ---------------------------------------------------------------------------------
    def checkpoint(self, epoch: int, step_in_epoch: int) -> None:
        """``last.pt`` at position (``epoch``, ``step_in_epoch``): rank 0 only, nothing without a resume_dir."""
        if self.ckpt_path is None or not self.main:
            return
        cfg = self.cfg
        save_checkpoint(self.ckpt_path, {
            "version": CHECKPOINT_VERSION, "fingerprint": self.fingerprint,
            "model": self.system.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": {"epoch": epoch, "lr": lr_at(cfg, epoch), "milestones": list(cfg.lr_milestones),
                          "gamma": cfg.lr_gamma},
            "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": self.global_step,
            "rng": rng_state(), "history": self.history, "epoch_acc": self.acc,
            "extra": self.extra_state.state_dict() if self.extra_state is not None else None,
            "config": to_dict(cfg),
        })

    def resume(self) -> None:
        """Continue from ``last.pt`` where it exists and was saved by this run (same fingerprint)."""
        path = self.ckpt_path
        if path is None or not path.exists():
            return
        ck = load_checkpoint(path)
        if ck.get("fingerprint") != self.fingerprint:
            if self.main:
                logger.warning("warning: %s: saved by a run with other settings or starting weights; "
                               "starting afresh", path)
            return
        try:
            self.system.load_state_dict(ck["model"])
            self.optimizer.load_state_dict(ck["optimizer"])
        except (RuntimeError, KeyError, ValueError) as e:
            raise CheckpointError(f"does not fit this system: {str(e)[:300]}", path) from None
        if self.extra_state is not None and ck.get("extra") is not None:
            self.extra_state.load_state_dict(ck["extra"])
        set_rng_state(ck["rng"])
        self.history = ck["history"]
        self.start_epoch, self.start_step = int(ck["epoch"]), int(ck["step_in_epoch"])
        self.global_step = int(ck["global_step"])
        self.acc = ck["epoch_acc"]
        self.history["resumed_at"].append(self.global_step)
        if self.main:
            # a warning: a resumed run is the exception, and it must show in a stage's log even unconfigured
            logger.warning("resuming from %s (epoch %d, step %d, global step %d)", path, self.start_epoch + 1,
                           self.start_step, self.global_step)

    # -- one epoch ---------------------------------------------------------------------------------------------
    def run_epoch(self, epoch: int, stop: "StopFlag") -> None:
        from tqdm import tqdm

        cfg = self.cfg
        lr = lr_at(cfg, epoch)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        first = self.start_step if epoch == self.start_epoch else 0
        if epoch != self.start_epoch:
            self.acc = _new_epoch_acc()
        self.sampler.set_epoch(epoch, first)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        bar = tqdm(total=self.sampler.steps_per_epoch, initial=first, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                   disable=not (self.progress and self.main), dynamic_ncols=True, leave=False, file=sys.stderr)
        self._t_prev = time.perf_counter()
        for step_in_epoch, batch in enumerate(self.loader, start=first):
            batch, output, total, hook_logs, skip = self.process_batch(batch, epoch, step_in_epoch)
            reduced, stop_now = self.record_step(output, total, hook_logs, skip, epoch, lr, step_in_epoch > first,
                                                 stop)
            bar.update(1)
            if self.main:
                bar.set_postfix(loss=f"{reduced['loss']:.4f}", refresh=False)
            if stop_now:
                self.checkpoint(epoch, step_in_epoch + 1)
                bar.close()
                where = f"{self.ckpt_path}" if self.ckpt_path is not None else "nowhere (no resume_dir)"
                raise TrainingInterrupted(
                    f"training stopped by {stop.name} at epoch {epoch + 1}, step {step_in_epoch + 1} "
                    f"(global step {self.global_step}); state saved to {where}; run again to resume",
                    stop.signum if stop.signum is not None else int(signal.SIGTERM))
            if (cfg.checkpoint_every and self.global_step % cfg.checkpoint_every == 0
                    and step_in_epoch + 1 < self.sampler.steps_per_epoch):   # the epoch's end saves anyway
                self.checkpoint(epoch, step_in_epoch + 1)
        bar.close()
        self.end_epoch(epoch, lr)

    # -- one step ----------------------------------------------------------------------------------------------
    def process_batch(self, batch: dict[str, Any], epoch: int, step_in_epoch: int) -> tuple[Any, ...]:
        """Forward, the total loss (the hook's or the system's), backward and the optimizer step (unless the
        batch is skipped), then the step callback. Returns ``(batch, output, total, hook_logs, skipped)``."""
        import torch.distributed as dist

        cfg, info = self.cfg, self.info
        torch.manual_seed(step_seed(cfg.seed, epoch, step_in_epoch, info.rank))
        batch = to_device(batch, self.device)
        output = self.model(batch)
        if self.loss_hook is not None:
            total, hook_logs = self.loss_hook(batch, output, self.global_step)
        else:
            total, hook_logs = output.loss, {}
        skip = total is None
        if info.distributed:      # skipped only where every rank skips (DDP needs every backward)
            flag = torch.tensor([0.0 if skip else 1.0], dtype=torch.float64)
            self.keep.append(flag)
            dist.all_reduce(flag)
            if skip and float(flag[0]) > 0:
                total, skip = output.loss * 0.0, False
        if not skip and not torch.isfinite(total.detach()).all():
            raise MotionHintError(f"the training loss became {float(total.detach())} at epoch "
                                  f"{epoch + 1}, step {step_in_epoch} (global step {self.global_step})")
        if not skip:
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
            self.optimizer.step()
        elif info.distributed:    # every rank skips: release DDP's pending reduction, no step
            self.optimizer.zero_grad(set_to_none=True)
            (output.loss * 0.0).backward()
        if self.step_callback is not None:
            self.step_callback(batch, output, self.global_step)
        return batch, output, total, hook_logs, skip

    def record_step(self, output: Any, total: Any, hook_logs: Any, skip: bool, epoch: int, lr: float,
                    timed: bool, stop: "StopFlag") -> tuple[dict[str, float], bool]:
        """One collective per step (the losses averaged over ranks, and the stop flag), the epoch's sums, the
        history and the tracker's step metrics; advances the global step. Returns the averaged values and
        whether any rank was asked to stop. ``timed``: the step counts towards the epoch's speed (not the
        first of a segment, which waits for worker start-up)."""
        import torch.distributed as dist

        cfg, info, acc, history = self.cfg, self.info, self.acc, self.history
        values = {"loss": 0.0 if skip else float(total.detach().float().cpu()),
                  "skipped": 1.0 if skip else 0.0}
        for k, v in dict(getattr(output, "terms", {}) or {}).items():
            s = _scalar(v)
            if s is not None:
                values[f"{k}"] = s
        for k, v in dict(hook_logs or {}).items():
            s = _scalar(v)
            if s is not None:
                values[f"{k}"] = s
        if self.log_keys is None:
            self.log_keys = sorted(values)
        log_keys = self.log_keys
        vec = torch.tensor([values.get(k, 0.0) for k in log_keys] + [1.0 if stop.set else 0.0],
                           dtype=torch.float64)
        if info.distributed:
            self.keep.append(vec)
            dist.all_reduce(vec)          # gloo / nccl: sum
            vec[:-1] /= info.world_size
        reduced = {k: float(vec[i]) for i, k in enumerate(log_keys)}
        stop_now = float(vec[-1]) > 0

        now = time.perf_counter()
        dt = now - self._t_prev
        self._t_prev = now
        acc["steps"] += 1
        if skip:
            acc["skipped"] = acc.get("skipped", 0) + 1
            history["skipped_batches"] = history.get("skipped_batches", 0) + 1
        else:
            acc["loss_sum"] += reduced["loss"]
        for k, v in reduced.items():
            if k not in ("loss", "skipped"):
                acc["terms_sum"][k] = acc["terms_sum"].get(k, 0.0) + v
        if timed:
            acc["seconds"] += dt
            acc["samples"] += cfg.batch_size * info.world_size
        history["loss"].append(float("nan") if skip else reduced["loss"])
        self.global_step += 1
        global_step, tracker = self.global_step, self.tracker
        if global_step % cfg.log_every == 0:
            entry = {"step": global_step, "epoch": epoch, "lr": lr, **reduced}
            history["logs"].append(entry)
            if tracker is not None and self.main:
                tracker.log_metrics({f"train/{k}": v for k, v in reduced.items()} | {"train/lr": lr},
                                    step=global_step)
        if (cfg.disp_image_every and tracker is not None and self.main
                and global_step % cfg.disp_image_every == 0 and getattr(output, "disp", None) is not None):
            tracker.log_image(disparity_image(output.disp[0]), "disparity", step=global_step)
        return reduced, stop_now

    def end_epoch(self, epoch: int, lr: float) -> None:
        """The epoch's summary (history, tracker, one line on the log), then the checkpoint at its end."""
        cfg, acc = self.cfg, self.acc
        steps = max(1, acc["steps"])
        skipped = int(acc.get("skipped", 0))
        summary = {"epoch": epoch, "lr": lr, "steps": acc["steps"], "skipped_batches": skipped,
                   "loss": (acc["loss_sum"] / (acc["steps"] - skipped)) if acc["steps"] > skipped
                   else None,
                   **{k: v / steps for k, v in sorted(acc["terms_sum"].items())},
                   "seconds": acc["seconds"],
                   "samples_per_s": (acc["samples"] / acc["seconds"]) if acc["seconds"] > 0 else None}
        self.history["epochs"].append(summary)
        if self.tracker is not None and self.main:
            self.tracker.log_metrics({f"epoch/{k}": v for k, v in summary.items()
                                      if k != "epoch" and v is not None}, step=self.global_step)
        if self.main and self.progress:
            sps = summary["samples_per_s"]
            loss_txt = "-" if summary["loss"] is None else f"{summary['loss']:.5f}"
            logger.info("epoch %d/%d: loss %s, lr %.2e%s%s", epoch + 1, cfg.epochs, loss_txt, lr,
                        f", {skipped} batch(es) skipped" if skipped else "", f", {sps:.2f} samples/s" if sps else "")
        self.acc = _new_epoch_acc()
        self.checkpoint(epoch + 1, 0)
        self.start_step = 0

    # -- the end -----------------------------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Every rank ends with rank 0's model; rank 0 saves the system and the history. Returns the history."""
        import torch.distributed as dist

        history, system, info = self.history, self.system, self.info
        history["global_step"] = self.global_step
        history["final"] = dict(history["epochs"][-1]) if history["epochs"] else {}
        system.eval()
        if info.distributed:
            # every rank ends with rank 0's model: the batch-norm statistics of the last step are per rank
            with torch.no_grad():
                for buf in system.buffers():
                    dist.broadcast(buf, src=0)
                sums = torch.stack([p.detach().double().sum() for p in system.parameters()])
                lo, hi = sums.clone(), sums.clone()
                self.keep.extend([lo, hi])
                dist.all_reduce(lo, op=dist.ReduceOp.MIN)
                dist.all_reduce(hi, op=dist.ReduceOp.MAX)
            history["ranks_agree"] = bool(torch.equal(lo, hi))
            if not history["ranks_agree"]:
                raise MotionHintError("the processes' weights diverged during distributed training")
            dist.barrier()
            del self.model            # the DDP reducer goes first, while the group is still registered
            gc.collect()
        if self.out_dir is not None and self.main:
            out = Path(self.out_dir)
            out.mkdir(parents=True, exist_ok=True)
            system.save(out, epoch=len(history["epochs"]))
            write_json(out / HISTORY_NAME, _jsonable(history))
        if info.distributed:
            dist.barrier()
            if self.created_group:
                dist.destroy_process_group()
            self.keep.clear()
        return history


def train(system: torch.nn.Module, dataset: Any, cfg: TrainConfig, out_dir: str | Path | None = None,
          resume_dir: str | Path | None = None, device: Any = "auto", tracker: Any = None,
          loss_hook: Callable[[dict, Any, int], tuple[torch.Tensor, dict]] | None = None,
          step_callback: Callable[[dict, Any, int], None] | None = None, progress: bool = True,
          extra_state: Any = None) -> dict[str, Any]:
    """Train ``system`` on ``dataset`` (see the module doc); returns the history dict.

    ``out_dir``: where rank 0 saves the trained system (``system.save``) and ``train_history.json``
    (None: nothing saved). ``resume_dir``: where ``last.pt`` lives (None: no checkpoints, no resumption).
    ``extra_state``: an object with ``state_dict()`` / ``load_state_dict(d)`` (tensors, numbers, strings,
    lists and dicts only) saved with and restored from the checkpoint.
    """
    run = _Trainer(system, dataset, cfg, out_dir, resume_dir, device, tracker, loss_hook, step_callback, progress,
                   extra_state)
    run.set_up()
    run.resume()
    run.make_loader()
    with StopFlag() as stop:
        try:
            for epoch in range(run.start_epoch, cfg.epochs):
                run.run_epoch(epoch, stop)
        finally:
            run.close_loader()
    return run.finish()


def _worker_init(worker_id: int) -> None:
    """:func:`motionhint.ssmvo.data.worker_init` (one thread, SIGTERM ignored), and SIGINT ignored too: Ctrl-C
    reaches the whole process group, and the trainer, not the worker, decides when to stop."""
    from motionhint.ssmvo.data import worker_init

    worker_init(worker_id)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if torch.is_tensor(obj):
        return _jsonable(obj.tolist())
    return obj
