"""The tensor contract between window assembly, interventions, the model and scoring.

One `WindowBatch` holds B windows of T sampled frames.  Node slot 0 is the ego
(whole-frame box), slots 1..K the top-K Thing nodes of each frame (see
schemas/graphs.py).  Frames stay uint8 until the model normalises them, so a
batch of 1+N interventions costs little memory.

Objects (schemas/graphs.py, "Objects"): the unit an intervention removes.  Every
box of an object in a frame (``object_box`` / ``object_id``, M slots per frame,
also the boxes of frames where it is not among the top-K nodes) and every node
whose ``node_object_id`` is that object.  Without the object fields (a batch built
by hand) a node's object is its track id and only node boxes are removed.

``future_response`` (B, T, D): the response label of frame t+1 .. t+D for each
step t of the window (-1 where unknown, e.g. past the clip's end), what the TRN
decoder is supervised with.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Optional, Sequence

import torch
import torch.nn.functional as F

# fields whose dim 2 (M, object slots per frame) differs between clips: padded when batched
_OBJECT_SLOT_FIELDS = {"object_id": -1, "object_box": 0.0, "object_causal": -1}
PER_WINDOW_FIELDS = ("intention", "response", "cause")  # (B,); every other field has a frame axis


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
    node_object_id: Optional[torch.Tensor] = None   # (B, T, N) int64 object of each node; ego -2, empty -1
    object_id: Optional[torch.Tensor] = None        # (B, T, M) int64 object of each box; -1 = empty slot
    object_box: Optional[torch.Tensor] = None       # (B, T, M, 4) float32 xyxy model px
    future_response: Optional[torch.Tensor] = None  # (B, T, D) int64 labels of frames t+1..t+D; -1 unknown
    node_class: Optional[torch.Tensor] = None       # (B, T, N) int64 labelspace.THING_CLASSES index; -1 ego/empty
    cause: Optional[torch.Tensor] = None            # (B,) int64 hdd_layout.CAUSE_CLASSES index of the label; -1 unknown
    # (B, T, M) int64 per object slot, SynthHDD truth (stages/driver_model/windows.py): 1 = removing the
    # object makes the ego go, 0 = it does not, -1 = unknown
    object_causal: Optional[torch.Tensor] = None

    @property
    def batch_size(self) -> int:
        return self.frames.shape[0]

    @property
    def node_object(self) -> torch.Tensor:
        """(B, T, N) the object each node belongs to (its track id when no object ids were assembled)."""
        return self.node_track_id if self.node_object_id is None else self.node_object_id

    def _map(self, fn) -> "WindowBatch":
        return replace(self, **{f.name: (None if getattr(self, f.name) is None else fn(f.name, getattr(self, f.name)))
                                for f in fields(self)})

    def to(self, device, non_blocking: bool = False) -> "WindowBatch":
        return self._map(lambda _, v: v.to(device, non_blocking=non_blocking))

    def select(self, index) -> "WindowBatch":
        """Rows `index` (a slice, list or tensor of indices) as a new batch."""
        return self._map(lambda _, v: v[index])

    def sliding_windows(self, length: int) -> list["WindowBatch"]:
        """Every ``length``-frame window of a batch over a longer clip, in order (a clip of F frames
        gives F - length + 1); the per-window labels are kept as they are."""
        return [self._map(lambda name, v: v if name in PER_WINDOW_FIELDS else v[:, start:start + length])
                for start in range(self.frames.shape[1] - length + 1)]

    def repeat(self, n: int) -> "WindowBatch":
        """A batch of one window repeated n times (for 1+N interventions)."""
        assert self.batch_size == 1, "repeat() expects a single window"
        return self._map(lambda _, v: v.expand(n, *v.shape[1:]).clone())

    @staticmethod
    def cat(batches: Sequence["WindowBatch"]) -> "WindowBatch":
        first = batches[0]
        out = {}
        for f in fields(first):
            values = [getattr(b, f.name) for b in batches]
            if all(v is None for v in values):
                out[f.name] = None
                continue
            if any(v is None for v in values):
                raise ValueError(f"WindowBatch.cat: field {f.name!r} is set in some batches and not in others")
            if f.name in _OBJECT_SLOT_FIELDS:
                m = max(v.shape[2] for v in values)
                values = [_pad_slots(v, m, _OBJECT_SLOT_FIELDS[f.name]) for v in values]
            out[f.name] = torch.cat(values)
        return replace(first, **out)


def _pad_slots(v: torch.Tensor, m: int, fill) -> torch.Tensor:
    """Pad dim 2 of (B, T, M, ...) to m slots with ``fill``."""
    if v.shape[2] == m:
        return v
    pad = [0, 0] * (v.dim() - 3) + [0, m - v.shape[2]]
    return F.pad(v, pad, value=fill)
