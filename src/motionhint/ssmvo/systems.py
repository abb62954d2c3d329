"""SSM-VO systems (MonoDepth2, SC-Depth): networks + losses behind one interface.

Interface draft (being filled in): see the module docstring of the final version.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn


@dataclass
class SystemConfig:
    """``pretrain.<system>.model`` in params.yaml."""

    num_layers: int = 18
    height: int = 192
    width: int = 640
    scales: list[int] = field(default_factory=lambda: [0, 1, 2, 3])
    min_depth: float = 0.1
    max_depth: float = 100.0
    ssim_weight: float = 0.85
    photometric_weight: float = 1.0
    smoothness_weight: float = 1e-3
    geometry_weight: float = 0.5
    use_automask: bool = True
    use_ssim_mask: bool = True
    imagenet_weights: str = ""
    pose_batch: bool = True


@dataclass
class SystemOutput:
    loss: torch.Tensor
    terms: dict
    rel_prev: torch.Tensor
    rel_next: torch.Tensor
    sample_loss: torch.Tensor
    source_weights: torch.Tensor
    disp: torch.Tensor


class System(nn.Module):
    name: str = ""

    def forward(self, batch: dict) -> SystemOutput:  # pragma: no cover - draft
        raise NotImplementedError

    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - draft
        raise NotImplementedError

    def predict_relative(self, img_a: torch.Tensor, img_b: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def save(self, out_dir: str | Path) -> None:  # pragma: no cover - draft
        raise NotImplementedError

    @classmethod
    def load(cls, in_dir: str | Path, cfg: SystemConfig | None = None) -> "System":  # pragma: no cover
        raise NotImplementedError


class MonoDepth2System(System):
    name = "monodepth2"


class SCDepthSystem(System):
    name = "scdepth"


SYSTEMS = {"monodepth2": MonoDepth2System, "scdepth": SCDepthSystem}


def build_system(name: str, cfg: SystemConfig) -> System:
    return SYSTEMS[name](cfg)
