"""The trainer's settings (:class:`TrainConfig`, its learning-rate schedule :func:`lr_at`) and the ``pretrain``
params section they come from (``pretrain.common`` + ``pretrain.<system>``, :func:`load_pretrain_settings`; the
fine-tuner reads the same settings)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Union

from motionhint.config import from_dict, require

__all__ = ["TrainConfig", "lr_at", "PretrainCommon", "PretrainSystemParams", "PretrainSettings",
           "load_pretrain_settings"]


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


def lr_at(cfg: TrainConfig, epoch: int) -> float:
    """The learning rate of ``epoch`` (0-based): ``lr * gamma ** (number of milestones <= epoch)``."""
    return cfg.lr * cfg.lr_gamma ** sum(1 for m in cfg.lr_milestones if epoch >= m)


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
