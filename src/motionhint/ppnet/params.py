"""The ``ppnet`` section of params.yaml: the strict dataclasses that parse it (model shape and recipe
switches, training, and each variant's training poses and switches)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Literal

from motionhint.config import require
from motionhint.ppnet.labels import CENTRALIZE_MODES
from motionhint.ppnet.model import FEATURES, INPUT_NORMS, RESIDUALS

__all__ = ["ModelParams", "TrainParams", "SetupEntry", "VariantParams", "PPnetParams", "parse_ppnet_params"]

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass
class ModelParams:
    """``ppnet.model``: the network's shape (the authors' released weights: 20, 8, 1)."""

    seq_len: int = 20
    hidden: int = 8
    layers: int = 1
    input_norm: Literal["none", "step"] = "none"                 # "step": see PPNet (scale-invariant form)
    residual: Literal["none", "constant_velocity", "constant_velocity_local"] = "none"   # heads correct CV
    features: Literal["poses", "steps"] = "poses"                # "steps": the LSTM reads frame-to-frame motions

    def validate(self, where: str) -> None:
        require(self.seq_len >= 2, f"{where}.seq_len", f"must be at least 2, got {self.seq_len}")
        require(self.input_norm in INPUT_NORMS, f"{where}.input_norm",
                f"must be one of {', '.join(INPUT_NORMS)}, got {self.input_norm!r}")
        require(self.residual in RESIDUALS, f"{where}.residual",
                f"must be one of {', '.join(RESIDUALS)}, got {self.residual!r}")
        require(self.features in FEATURES, f"{where}.features",
                f"must be one of {', '.join(FEATURES)}, got {self.features!r}")
        require(self.hidden >= 1, f"{where}.hidden", f"must be at least 1, got {self.hidden}")
        require(self.layers >= 1, f"{where}.layers", f"must be at least 1, got {self.layers}")


@dataclass
class TrainParams:
    """``ppnet.train``: optimisation, validation split and evaluation settings shared by every variant."""

    epochs: int = 60
    batch_size: int = 64
    lr: float = 1e-3
    lr_schedule: Literal["constant", "cosine"] = "constant"   # cosine: lr -> lr * lr_final over the epochs
    lr_final: float = 0.01                   # the cosine schedule's last-epoch factor
    mirror: bool = False                     # reflect a random half of the training windows left-right each epoch
    betas: tuple[float, float] = (0.9, 0.999)
    gamma: float = 0.1                       # weight of the log-variance term (eq. 2)
    k: float = 0.5                           # power of the residual term (eq. 2)
    val_every: int = 10                      # one block in val_every is validation
    val_block: int = 250                     # windows per validation block (contiguous)
    threshold: float = 0.825                 # confidence threshold of the pass rate
    eval_scales: list[float] = field(default_factory=lambda: [0.5, 2.0])
    auto_systems: list[str] = field(default_factory=lambda: ["monodepth2", "scdepth"])
    figure_sequence: str = "09"
    progress: bool = True                    # tqdm progress bar
    threads: int = 1                         # torch intra-op threads while training (0: the process's setting)

    def validate(self, where: str) -> None:
        require(self.epochs >= 1, f"{where}.epochs", f"must be at least 1, got {self.epochs}")
        require(self.batch_size >= 1, f"{where}.batch_size", f"must be at least 1, got {self.batch_size}")
        require(self.lr > 0, f"{where}.lr", f"must be positive, got {self.lr}")
        require(self.lr_schedule in ("constant", "cosine"), f"{where}.lr_schedule",
                f"must be constant or cosine, got {self.lr_schedule!r}")
        require(0 < self.lr_final <= 1, f"{where}.lr_final", f"must lie in (0, 1], got {self.lr_final}")
        require(all(0.0 <= b < 1.0 for b in self.betas), f"{where}.betas", f"must lie in [0, 1), got {self.betas}")
        require(self.gamma >= 0, f"{where}.gamma", f"must be >= 0, got {self.gamma}")
        require(self.k > 0, f"{where}.k", f"must be positive, got {self.k}")
        require(self.val_every >= 2, f"{where}.val_every", f"must be at least 2, got {self.val_every}")
        require(self.val_block >= 1, f"{where}.val_block", f"must be at least 1, got {self.val_block}")
        require(self.threads >= 0, f"{where}.threads", f"must be >= 0, got {self.threads}")
        require(0.0 < self.threshold < 1.0, f"{where}.threshold", f"must lie in (0, 1), got {self.threshold}")
        require(all(s > 0 for s in self.eval_scales), f"{where}.eval_scales",
                f"must be positive factors, got {self.eval_scales}")
        for i, s in enumerate(self.auto_systems):
            require(bool(_NAME_RE.match(s)), f"{where}.auto_systems[{i}]", f"not a valid system name: {s!r}")
        require(bool(_NAME_RE.match(self.figure_sequence)), f"{where}.figure_sequence",
                f"not a valid sequence name: {self.figure_sequence!r}")


@dataclass
class SetupEntry:
    """One source of training poses: ``ground_truth`` (``dataset.root`` poses) or an imported source."""

    source: str
    sequences: list[str]

    def validate(self, where: str) -> None:
        require(bool(_NAME_RE.match(self.source)), f"{where}.source", f"not a valid source name: {self.source!r}")
        require(len(self.sequences) > 0, f"{where}.sequences", "must list at least one sequence")
        for i, s in enumerate(self.sequences):
            require(bool(_NAME_RE.match(s)), f"{where}.sequences[{i}]", f"not a valid sequence name: {s!r}")
        require(len(set(self.sequences)) == len(self.sequences), f"{where}.sequences", "lists a sequence twice")


@dataclass
class VariantParams:
    """``ppnet.variants.<name>``: where the training poses come from and the two switches."""

    setup: list[SetupEntry]
    centralize: Any = True       # true (= middle) | false (= start) | middle | first | start
    scale_augmentation: bool = True
    scale_range: list[float] | Literal["auto"] = "auto"

    def validate(self, where: str) -> None:
        require(len(self.setup) > 0, f"{where}.setup", "must list at least one source")
        require(isinstance(self.centralize, bool) or self.centralize in CENTRALIZE_MODES, f"{where}.centralize",
                f"expected true or false, or one of {', '.join(CENTRALIZE_MODES)}; got {self.centralize!r}")
        if not isinstance(self.scale_range, str):
            require(len(self.scale_range) == 2, f"{where}.scale_range",
                    f"must be [lo, hi] or 'auto', got {self.scale_range}")
            lo, hi = self.scale_range
            require(0 < lo <= hi, f"{where}.scale_range", f"must satisfy 0 < lo <= hi, got {self.scale_range}")


@dataclass
class PPnetParams:
    model: ModelParams = field(default_factory=ModelParams)
    train: TrainParams = field(default_factory=TrainParams)
    variants: dict[str, VariantParams] = field(default_factory=dict)

    def validate(self, where: str) -> None:
        for name in self.variants:
            require(bool(_NAME_RE.match(name)), f"{where}.variants", f"not a valid variant name: {name!r}")
            # motionhint.finetune.options.NO_PPNET: the ablation rows that use no PPnet, whose dep models/ppnet/none is a
            # git-tracked marker (a variant of that name would write over it)
            require(name != "none", f"{where}.variants", "'none' is reserved for the rows that use no PPnet")


def parse_ppnet_params(section: Any, where: str = "ppnet") -> PPnetParams:
    """The ``ppnet`` section of params.yaml as :class:`PPnetParams` (strict: unknown keys are errors)."""
    from motionhint.config import from_dict

    return from_dict(PPnetParams, section, where)
