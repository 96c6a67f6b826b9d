"""Seeded, resumable batch order and per-step randomness.

Every random choice of training is a pure function of (seed, training stage,
step): which windows form batch `step`, which tracklet the augmentation
removes, and the torch RNG state the model's dropout draws from.  A run
resumed from a checkpoint after step k therefore replays steps k+1.. exactly
as the uninterrupted run would, without having to restore sampler or worker
state (the checkpoint still stores the torch RNG state for inspection).

Batch order: windows are drawn without replacement in epochs; epoch e is a
permutation seeded by (seed, stage, e), and batch s takes positions
s*B .. s*B+B-1 of the concatenated epochs (a batch may straddle two epochs).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
from torch.utils.data import Sampler

_AUG_STREAM = 1  # distinct sub-streams of the same (seed, stage, step)
_TORCH_STREAM = 2


def step_seed(seed: int, stage: int, step: int, stream: int = 0) -> int:
    """A 63-bit seed for one (stage, step, stream)."""
    return int(np.random.SeedSequence([seed, stage, step, stream]).generate_state(2, np.uint64)[0] >> 1)


def step_rng(seed: int, stage: int, step: int) -> np.random.Generator:
    """Generator for the augmentation choices of one step."""
    return np.random.default_rng(np.random.SeedSequence([seed, stage, step, _AUG_STREAM]))


def torch_seed(seed: int, stage: int, step: int) -> int:
    """Seed for torch's global RNG (dropout) at one step."""
    return step_seed(seed, stage, step, _TORCH_STREAM)


class StepBatchSampler(Sampler[list[int]]):
    """Yields the index lists of batches `start .. stop-1` (0-based steps)."""

    def __init__(self, n: int, batch_size: int, seed: int, stage: int, start: int, stop: int):
        if n < 1:
            raise ValueError("no windows to sample from")
        self.n, self.batch_size, self.seed, self.stage = n, batch_size, seed, stage
        self.start, self.stop = start, stop
        self._perms: dict[int, np.ndarray] = {}

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.stage, epoch]))
            self._perms = {epoch: rng.permutation(self.n)}  # keep one epoch: O(n) memory
        return self._perms[epoch]

    def batch(self, step: int) -> list[int]:
        positions = range(step * self.batch_size, (step + 1) * self.batch_size)
        return [int(self._perm(p // self.n)[p % self.n]) for p in positions]

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.stop):
            yield self.batch(step)

    def __len__(self) -> int:
        return max(self.stop - self.start, 0)
