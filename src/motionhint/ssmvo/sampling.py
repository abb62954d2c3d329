"""What decides the data order and the noise of every training step: functions of ``(seed, epoch, step)`` only, so
that a resumed run and every rank of a distributed one draw exactly what an uninterrupted run draws.

- :func:`epoch_permutation`: the sample order of one epoch, seeded by ``(seed, epoch)``;
- :class:`EpochBatchSampler`: rank ``r`` of ``W`` takes slice ``r`` of each global batch of that order; a resumed
  epoch skips the batches it had already consumed;
- :func:`step_seed`: the seed of the global torch generator (noise in the losses) before each step.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
from torch.utils.data import Sampler

__all__ = ["step_seed", "epoch_permutation", "EpochBatchSampler"]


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
