"""Multi-process training under ``torchrun``: the rank and world size of this process, and joining the process
group (gloo on the CPU; gloo for the CPU collectives and NCCL on CUDA)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from motionhint.errors import MotionHintError

__all__ = ["DistInfo", "dist_info", "is_main_process", "init_distributed"]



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


def init_distributed(info: DistInfo, device: torch.device) -> tuple[torch.device, bool]:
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
