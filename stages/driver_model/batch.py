"""The tensor contract between window assembly, interventions, the model and scoring.

One `WindowBatch` holds B windows of T sampled frames.  Node slot 0 is the ego
(whole-frame box), slots 1..K the top-K Thing nodes of each frame (see
schemas/graphs.py).  Frames stay uint8 until the model normalises them, so a
batch of 1+N interventions costs little memory.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Sequence

import torch


@dataclass
class WindowBatch:
    frames: torch.Tensor         # (B, T, H, W, 3) uint8, model size (224x224)
    mask: torch.Tensor           # (B, T, H, W) float32, 1 = keep (partial-conv mask)
    node_box: torch.Tensor       # (B, T, N, 4) float32 xyxy, model px; N = K + 1, slot 0 = ego
    node_valid: torch.Tensor     # (B, T, N) bool
    node_track_id: torch.Tensor  # (B, T, N) int64; ego = -2, empty = -1
    thing_adj: torch.Tensor      # (B, T, N, N) float32 spatial indicator 1[d <= mu]
    stuff_mask: torch.Tensor     # (B, T, S, 28, 28) float32
    stuff_adj: torch.Tensor      # (B, T, S) float32 spatial indicator ego<->stuff
    intention: torch.Tensor      # (B,) int64, -1 = unlabelled
    response: torch.Tensor       # (B,) int64 (0 go, 1 stop), -1 = unlabelled

    @property
    def batch_size(self) -> int:
        return self.frames.shape[0]

    def to(self, device, non_blocking: bool = False) -> "WindowBatch":
        return replace(self, **{f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
                                for f in fields(self)})

    def select(self, index) -> "WindowBatch":
        """Rows `index` (a slice, list or tensor of indices) as a new batch."""
        return replace(self, **{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def repeat(self, n: int) -> "WindowBatch":
        """A batch of one window repeated n times (for 1+N interventions)."""
        assert self.batch_size == 1, "repeat() expects a single window"
        return replace(self, **{f.name: getattr(self, f.name).expand(n, *getattr(self, f.name).shape[1:]).clone()
                                for f in fields(self)})

    @staticmethod
    def cat(batches: Sequence["WindowBatch"]) -> "WindowBatch":
        first = batches[0]
        return replace(first, **{f.name: torch.cat([getattr(b, f.name) for b in batches])
                                 for f in fields(first)})
