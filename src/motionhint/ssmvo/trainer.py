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
"""

from __future__ import annotations

import collections
import contextlib
import gc
import logging
import math
import os
import random
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Union

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from motionhint.config import from_dict, params_hash, require, to_dict
from motionhint.errors import CheckpointError, DatasetError, MotionHintError
from motionhint.fileio import atomic_path, write_json
from motionhint.optim import Adam

__all__ = ["TrainConfig", "train", "TrainingInterrupted", "DistInfo", "dist_info", "is_main_process",
           "EpochBatchSampler", "lr_at", "step_seed", "CHECKPOINT_NAME", "HISTORY_NAME", "to_device",
           "disparity_image", "PretrainCommon", "PretrainSystemParams", "PretrainSettings",
           "load_pretrain_settings"]

logger = logging.getLogger(__name__)

CHECKPOINT_NAME = "last.pt"
HISTORY_NAME = "train_history.json"
CHECKPOINT_VERSION = 1
# configuration fields that do not change the numbers (a run may resume with other values)
_NEUTRAL_FIELDS = ("epochs", "num_workers", "log_every", "disp_image_every", "checkpoint_every")


@dataclass
class TrainConfig:
    """Training settings (``pretrain.common.train`` merged with ``pretrain.<system>.train``)."""

    epochs: int = 20
    batch_size: int = 12                 # per process
    lr: float = 1e-4
    lr_milestones: list[int] = field(default_factory=lambda: [15])   # epochs where lr *= lr_gamma
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    num_workers: int = 2
    max_steps_per_epoch: int | None = None   # a cap for small profiles; None = the whole epoch
    log_every: int = 10                  # steps between metric logs
    disp_image_every: int = 250          # steps between disparity images (0 = never)
    seed: int = 0
    grad_clip: float = 0.0               # max gradient norm; 0 = no clipping
    checkpoint_every: int = 0            # steps between checkpoints; 0 = at the end of every epoch only

    def validate(self, where: str) -> None:
        require(self.epochs >= 0, f"{where}.epochs", "must be >= 0")
        require(self.batch_size >= 1, f"{where}.batch_size", "must be >= 1")
        require(self.lr > 0, f"{where}.lr", "must be > 0")
        require(all(m >= 1 for m in self.lr_milestones), f"{where}.lr_milestones", "epochs must be >= 1")
        require(list(self.lr_milestones) == sorted(set(self.lr_milestones)), f"{where}.lr_milestones",
                "must be increasing")
        require(0 < self.lr_gamma <= 1, f"{where}.lr_gamma", "must be in (0, 1]")
        require(self.weight_decay >= 0, f"{where}.weight_decay", "must be >= 0")
        require(self.num_workers >= 0, f"{where}.num_workers", "must be >= 0")
        require(self.max_steps_per_epoch is None or self.max_steps_per_epoch >= 1,
                f"{where}.max_steps_per_epoch", "must be >= 1 or null")
        require(self.log_every >= 1, f"{where}.log_every", "must be >= 1")
        require(self.disp_image_every >= 0, f"{where}.disp_image_every", "must be >= 0")
        require(self.grad_clip >= 0, f"{where}.grad_clip", "must be >= 0")
        require(self.checkpoint_every >= 0, f"{where}.checkpoint_every", "must be >= 0")


class TrainingInterrupted(MotionHintError):
    """Training stopped on SIGTERM or SIGINT after saving its state; running again resumes.

    ``exit_code`` is the shell's for the signal: 143 (SIGTERM, also the class default) or 130 (SIGINT)."""

    exit_code = 128 + int(signal.SIGTERM)

    def __init__(self, message: str, signum: int = int(signal.SIGTERM)):
        super().__init__(message)
        self.signum = int(signum)
        self.exit_code = 128 + self.signum


@dataclass
class PretrainCommon:
    """``pretrain.common``: what both systems share (the fine-tuner reads it too)."""

    height: int = 96
    width: int = 320
    augment: bool = True
    cache: Union[bool, Literal["memory"]] = "memory"   # false | true (per worker) | memory (built once)
    inference_batch_size: int = 16
    step_stride: int = 1           # median_step_m uses the motions k -> k + 1 for k = 0, stride, 2 stride, ...
    train: dict[str, Any] = field(default_factory=dict)   # TrainConfig keys
    # epochs of a system started from init_from (null: train.epochs); 0 imports the published weights unchanged
    init_epochs: int | None = None

    def validate(self, where: str) -> None:
        require(self.init_epochs is None or self.init_epochs >= 0, f"{where}.init_epochs", "must be >= 0 or null")
        for k in ("height", "width"):
            v = getattr(self, k)
            require(v >= 64 and v % 32 == 0, f"{where}.{k}", f"must be a multiple of 32 and at least 64 (the "
                    f"encoders' stride-32 features need 2 pixels for their reflection padding), got {v}")
        require(self.inference_batch_size >= 1, f"{where}.inference_batch_size", "must be >= 1")
        require(self.step_stride >= 1, f"{where}.step_stride", "must be >= 1")
        from_dict(TrainConfig, self.train, f"{where}.train")


@dataclass
class PretrainSystemParams:
    """``pretrain.<system>``: the model configuration, training overrides, an optional starting checkpoint."""

    init_from: str = ""            # a published checkpoint folder (MonoDepth2 / SC-Depth format); "" = scratch
    height: int | None = None      # this system's resolution; null = pretrain.common's
    width: int | None = None
    model: dict[str, Any] = field(default_factory=dict)   # SystemConfig keys (height/width: see above)
    train: dict[str, Any] = field(default_factory=dict)   # TrainConfig keys, over pretrain.common.train

    def validate(self, where: str) -> None:
        for k in ("height", "width"):
            v = getattr(self, k)
            require(v is None or (v >= 64 and v % 32 == 0), f"{where}.{k}",
                    f"must be null or a multiple of 32 and at least 64, got {v}")


@dataclass
class PretrainSettings:
    """Everything a stage needs about one system, resolved from params.yaml."""

    system: str
    height: int
    width: int
    augment: bool
    cache: Any
    inference_batch_size: int
    step_stride: int
    init_from: str
    model: Any                     # motionhint.ssmvo.systems.SystemConfig
    train: TrainConfig


def load_pretrain_settings(params: dict[str, Any], system: str) -> PretrainSettings:
    """Resolve ``pretrain.common`` + ``pretrain.<system>`` (strictly) for ``system``.

    The training seed defaults to the top-level ``seed``; the model's height and width are
    ``pretrain.<system>.height/width`` when set, else ``pretrain.common``'s (setting them under ``model`` is
    an error). A system with ``init_from`` trains ``pretrain.common.init_epochs`` epochs when that is set (0:
    the published weights are imported unchanged, as the authors fine-tune the published model directly).
    The fine-tuner reads the same settings.
    """
    from motionhint.config import get_section
    from motionhint.errors import ParamsError
    from motionhint.ssmvo.systems import SYSTEMS, SystemConfig

    if system not in SYSTEMS:
        raise ParamsError(f"unknown system '{system}' (known: {', '.join(sorted(SYSTEMS))})", "params.yaml")
    common = from_dict(PretrainCommon, get_section(params, "pretrain.common"), "pretrain.common")
    own = from_dict(PretrainSystemParams, get_section(params, f"pretrain.{system}"), f"pretrain.{system}")
    for key in ("height", "width"):
        if key in own.model:
            raise ParamsError(f"pretrain.{system}.model.{key}: set pretrain.common.{key} (or "
                              f"pretrain.{system}.{key}) instead", "params.yaml")
    height = own.height if own.height is not None else common.height
    width = own.width if own.width is not None else common.width
    model = from_dict(SystemConfig, {**own.model, "height": height, "width": width}, f"pretrain.{system}.model")
    seed = params.get("seed", 0)
    train_over = {"seed": seed, **common.train, **own.train}
    if own.init_from and common.init_epochs is not None:
        train_over["epochs"] = common.init_epochs
    train_cfg = from_dict(TrainConfig, train_over, f"pretrain.{system}.train")
    return PretrainSettings(system=system, height=height, width=width, augment=common.augment,
                            cache=common.cache, inference_batch_size=common.inference_batch_size,
                            step_stride=common.step_stride, init_from=own.init_from, model=model,
                            train=train_cfg)


# --------------------------------------------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------------------------------------------

def lr_at(cfg: TrainConfig, epoch: int) -> float:
    """The learning rate of ``epoch`` (0-based): ``lr * gamma ** (number of milestones <= epoch)``."""
    return cfg.lr * cfg.lr_gamma ** sum(1 for m in cfg.lr_milestones if epoch >= m)


def step_seed(seed: int, epoch: int, step: int, rank: int = 0) -> int:
    """The seed of the global torch generator for one step (a 63-bit integer)."""
    ss = np.random.SeedSequence([int(seed), int(epoch), int(step), int(rank)], spawn_key=(2,))
    hi, lo = (int(v) for v in ss.generate_state(2, np.uint32))
    return ((hi << 32) | lo) & ((1 << 63) - 1)


def epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    """The sample order of one epoch: a permutation of ``range(n)`` seeded by ``(seed, epoch)``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)], spawn_key=(1,)))
    return rng.permutation(n)


class EpochBatchSampler(Sampler):
    """Batches of ``(epoch, index)`` pairs: rank ``r`` of ``W`` takes slice ``r`` of each global batch.

    Every rank computes the same permutation, so the shards are disjoint and deterministic; incomplete
    global batches at the end of an epoch are dropped. ``set_epoch(e, start_step)`` selects the epoch and
    skips the first ``start_step`` steps (a resumed epoch).
    """

    def __init__(self, num_samples: int, batch_size: int, seed: int, world_size: int = 1, rank: int = 0,
                 max_steps: int | None = None):
        self.num_samples = int(num_samples)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.world_size = int(world_size)
        self.rank = int(rank)
        full = self.num_samples // (self.batch_size * self.world_size)
        self.steps_per_epoch = full if max_steps is None else min(full, int(max_steps))
        self.epoch = 0
        self.start_step = 0

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        self.epoch = int(epoch)
        self.start_step = int(start_step)

    def batch_indices(self, epoch: int, step: int) -> np.ndarray:
        perm = epoch_permutation(self.seed, epoch, self.num_samples)
        g = self.batch_size * self.world_size
        return perm[step * g + self.rank * self.batch_size: step * g + (self.rank + 1) * self.batch_size]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        perm = epoch_permutation(self.seed, self.epoch, self.num_samples)
        g = self.batch_size * self.world_size
        for step in range(self.start_step, self.steps_per_epoch):
            lo = step * g + self.rank * self.batch_size
            yield [(self.epoch, int(i)) for i in perm[lo: lo + self.batch_size]]

    def __len__(self) -> int:
        return max(0, self.steps_per_epoch - self.start_step)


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
# distributed
# --------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def dist_info() -> DistInfo:
    """Rank and world size from torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``)."""
    try:
        ws = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError:
        raise MotionHintError("WORLD_SIZE / RANK / LOCAL_RANK must be integers") from None
    return DistInfo(rank=rank, world_size=max(1, ws), local_rank=local)


def is_main_process() -> bool:
    return dist_info().is_main


def _init_distributed(info: DistInfo, device: torch.device) -> tuple[torch.device, bool]:
    """Join the process group when launched by torchrun; returns (device of this rank, whether we created it)."""
    import torch.distributed as dist

    if not info.distributed:
        return device, False
    if device.type == "cuda":
        device = torch.device("cuda", info.local_rank % max(1, torch.cuda.device_count()))
        torch.cuda.set_device(device)
    if dist.is_initialized():
        return device, False
    # on CUDA the small CPU collectives (logged losses, the fine-tuner's Pose Manager exchange) go through gloo
    backend = "cpu:gloo,cuda:nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, init_method="env://", rank=info.rank, world_size=info.world_size)
    return device, True


# --------------------------------------------------------------------------------------------------------------
# RNG states and checkpoints
# --------------------------------------------------------------------------------------------------------------

def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": [int(random.getstate()[0]), [int(v) for v in random.getstate()[1]]],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), None))
    if "cuda" in state and torch.cuda.is_available():
        with contextlib.suppress(Exception):
            torch.cuda.set_rng_state_all(state["cuda"])


def _fingerprint(cfg: TrainConfig, system: torch.nn.Module, n_samples: int, world_size: int) -> str:
    """What a resume state must match: the settings that change the numbers, the dataset size, the world size,
    the starting weights (a checksum: another seed or ``init_from`` is another run) and the library's source
    (:func:`motionhint.runtime.source_digest`: a state saved by other code is not resumed)."""
    from motionhint.runtime import source_digest

    c = to_dict(cfg)
    for k in _NEUTRAL_FIELDS:
        c.pop(k, None)
    with torch.no_grad():
        state = system.state_dict()
        shapes = [[k, list(v.shape)] for k, v in state.items()]
        sums = [[float(v.double().sum()), float(v.double().square().sum())] for v in state.values()
                if v.is_floating_point()]
    return params_hash({"cfg": c, "system": type(system).__name__, "shapes": shapes, "start": sums,
                        "samples": int(n_samples), "world_size": int(world_size), "code": source_digest()})


def _load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"cannot read the training checkpoint ({type(e).__name__}: {str(e)[:200]}); "
                              "delete it to start afresh", path) from None
    if not isinstance(ck, dict) or ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError("not a training checkpoint of this version; delete it to start afresh", path)
    return ck


def _save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


# --------------------------------------------------------------------------------------------------------------
# SIGTERM and SIGINT
# --------------------------------------------------------------------------------------------------------------

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class _StopFlag:
    """Sets itself on SIGTERM or SIGINT (main thread only; the first signal wins, a repeated one changes
    nothing); restores the previous handlers on exit."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.signum is None:
            self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else "a signal on another rank"

    def __exit__(self, *exc: Any) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous if previous is not None else signal.SIG_DFL)

    @property
    def set(self) -> bool:
        return self.signum is not None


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
        self.device, self.created_group = _init_distributed(info, _resolve(self.device))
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

        fingerprint = _fingerprint(cfg, self.system, n, info.world_size)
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
        _save_checkpoint(self.ckpt_path, {
            "version": CHECKPOINT_VERSION, "fingerprint": self.fingerprint,
            "model": self.system.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": {"epoch": epoch, "lr": lr_at(cfg, epoch), "milestones": list(cfg.lr_milestones),
                          "gamma": cfg.lr_gamma},
            "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": self.global_step,
            "rng": _rng_state(), "history": self.history, "epoch_acc": self.acc,
            "extra": self.extra_state.state_dict() if self.extra_state is not None else None,
            "config": to_dict(cfg),
        })

    def resume(self) -> None:
        """Continue from ``last.pt`` where it exists and was saved by this run (same fingerprint)."""
        path = self.ckpt_path
        if path is None or not path.exists():
            return
        ck = _load_checkpoint(path)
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
        _set_rng_state(ck["rng"])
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
    def run_epoch(self, epoch: int, stop: "_StopFlag") -> None:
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
                    timed: bool, stop: "_StopFlag") -> tuple[dict[str, float], bool]:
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
    with _StopFlag() as stop:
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
