"""Shared builders for the driver-model tests: a WindowBatch with real structure
(boxes inside the frame, distinct track ids per frame, ego in slot 0)."""
from __future__ import annotations

import pytest
import torch

from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID
from stages.driver_model.batch import WindowBatch


def build_batch(b: int = 2, t: int = 20, k: int = 20, s: int = 8, size: int = 224,
               n_tracks: int = 5, seed: int = 0) -> WindowBatch:
    """B windows; tracklet j (id 10 + j) appears in a random subset of frames at a random
    node slot with a box that drifts; random stuff masks / adjacency."""
    g = torch.Generator().manual_seed(seed)
    n = k + 1
    frames = torch.randint(0, 256, (b, t, size, size, 3), generator=g, dtype=torch.uint8)
    mask = torch.ones(b, t, size, size)
    box = torch.zeros(b, t, n, 4)
    box[:, :, 0] = torch.tensor([0.0, 0.0, size, size])
    valid = torch.zeros(b, t, n, dtype=torch.bool)
    valid[:, :, 0] = True
    tid = torch.full((b, t, n), EMPTY_TRACK_ID, dtype=torch.int64)
    tid[:, :, 0] = EGO_TRACK_ID
    for bi in range(b):
        for j in range(n_tracks):
            present = torch.rand(t, generator=g) < 0.7
            slot = 1 + int(torch.randint(0, k, (1,), generator=g))
            wh = 10 + 40 * torch.rand(2, generator=g)
            xy = (size - wh) * torch.rand(2, generator=g)
            for ti in range(t):
                sl = 1 + (slot - 1 + ti) % k       # slots move between frames
                while tid[bi, ti, sl] != EMPTY_TRACK_ID:
                    sl = 1 + sl % k
                if present[ti]:
                    d = torch.tensor([1.5 * ti, 0.5 * ti])
                    x1y1 = (xy + d).clamp(0, size - 1)
                    box[bi, ti, sl] = torch.cat([x1y1, (x1y1 + wh).clamp(max=size)])
                    valid[bi, ti, sl] = True
                    tid[bi, ti, sl] = 10 + j
    adj = (torch.rand(b, t, n, n, generator=g) < 0.5).float()
    adj = torch.maximum(adj, adj.transpose(-1, -2))
    stuff_mask = (torch.rand(b, t, s, 28, 28, generator=g) < 0.3).float()
    stuff_mask[:, :, -1] = 0                                    # one absent class
    stuff_adj = (torch.rand(b, t, s, generator=g) < 0.6).float()
    return WindowBatch(frames=frames, mask=mask, node_box=box, node_valid=valid,
                       node_track_id=tid, thing_adj=adj, stuff_mask=stuff_mask,
                       stuff_adj=stuff_adj, intention=torch.randint(0, 12, (b,), generator=g),
                       response=torch.randint(0, 2, (b,), generator=g))


@pytest.fixture
def make_batch():
    """The `build_batch` factory (importlib import mode: tests cannot import conftest)."""
    return build_batch


@pytest.fixture(autouse=True)
def _few_threads():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
