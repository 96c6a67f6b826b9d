"""Per-frame features of a driver model with a per-frame backbone, each distinct frame once.

With a per-frame backbone (MobileNetV2, `config: mobile`) and a graph variant, everything
before the temporal head is a function of one frame alone (model.py, steps 2-4): its
pixels and partial-conv mask through the backbone, its boxes, adjacency and stuff masks
through the graphs.  A window's outputs then need, per frame, only

- the ego feature (D,) and the ego attention G(ego, j) (N,) of the frame's graphs;
- the frame's share of the intention: the intention conv of its pooled top layer (I,)
  times its valid share, and that share (the intention is their ratio of sums over the
  window; mobilenet.py, "Why pooled");

and the TRN / LSTM head runs over the T frames.  `FrameFeatureCache` keeps those values
keyed by the frame's content (every input the per-frame part reads), so a frame is
computed once however many rows hold it:

- an intervention row changes only the frames where the removed object is (its boxes
  are holes in those frames, its nodes are dropped there), so the other frames come
  from the clean window;
- consecutive windows share 19 of their 20 frames, and removing an object changes a
  frame the same way in every window that holds it (intervention.py), so scoring every
  window of a clip computes about one new frame per window and row.

Exact: a frame's values are the same function of the same inputs as in the full forward;
only the batch a frame is computed in differs, which changes float32 results by rounding
(within the project's 1e-5 on probabilities; tests/driver_model/test_frame_features.py).
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import torch

from .batch import WindowBatch
from .model import DriverModel, ModelOutput, check_batch

# the per-frame inputs the backbone and graphs read (WindowBatch fields, (B, T, ...) each)
FRAME_INPUTS = ("frames", "mask", "node_box", "node_valid", "thing_adj", "stuff_mask", "stuff_adj")


def supports_frame_features(model) -> bool:
    """Whether `FrameFeatureCache` can run this model: a per-frame (MobileNetV2) backbone, one
    graph step per frame, a graph variant, in eval mode."""
    from .mobilenet import MobileNetV2Backbone

    cfg = getattr(model, "config", None)
    return (isinstance(model, DriverModel) and isinstance(model.backbone, MobileNetV2Backbone)
            and cfg.uses_graphs and cfg.temporal_stride_before_mixed3c == 1 and not model.training)


@dataclass(frozen=True)
class FrameValues:
    ego: torch.Tensor              # (D,)
    attention: torch.Tensor        # (N,) G(ego, j)
    intention_sum: torch.Tensor    # (I,) intention conv of the pooled top layer x its valid share
    valid_share: torch.Tensor      # () the share of the top layer's cells that are valid
    nodes: torch.Tensor | None = None   # (N, D) RoI node features: models with the single-shot risk head

    @property
    def nbytes(self) -> int:
        held = (self.ego, self.attention, self.intention_sum, self.valid_share) + \
            (() if self.nodes is None else (self.nodes,))
        return sum(v.numel() * v.element_size() for v in held)


class FrameFeatureCache:
    """outputs(batch) = model(batch) for a model `supports_frame_features` accepts, computing
    only the frames not seen before (see the module note).  Holds at most `max_bytes` of
    per-frame values (least recently used dropped first; a frame is about 1 KB for `mobile`)
    and runs at most `frames_per_forward` new frames through the backbone at once.  The values
    belong to the model's weights when first computed: use one cache per loaded model (the
    score stage makes one per clip)."""

    def __init__(self, model: DriverModel, max_bytes: int = 256 * 2 ** 20, frames_per_forward: int = 20) -> None:
        if not supports_frame_features(model):
            raise ValueError("FrameFeatureCache needs a driver model with a per-frame (MobileNetV2) backbone, a "
                             f"graph variant and one graph step per frame, in eval mode; got variant "
                             f"{getattr(getattr(model, 'config', None), 'variant', None)!r}, backbone "
                             f"{type(getattr(model, 'backbone', None)).__name__}"
                             f"{' in training mode' if getattr(model, 'training', False) else ''}")
        if frames_per_forward < 1:
            raise ValueError(f"frames_per_forward must be >= 1, got {frames_per_forward}")
        self.model, self.max_bytes, self.frames_per_forward = model, max_bytes, frames_per_forward
        self._values: OrderedDict[bytes, FrameValues] = OrderedDict()
        self._used = 0
        self.frames_computed = self.frames_reused = 0

    def __len__(self) -> int:
        return len(self._values)

    def clear(self) -> None:
        self._values.clear()
        self._used = 0

    @torch.inference_mode()
    def outputs(self, batch: WindowBatch) -> ModelOutput:
        """model(batch), from the per-frame values."""
        return self._head(self.frame_values(batch), batch)

    @torch.inference_mode()
    def frame_values(self, batch: WindowBatch) -> list[list[FrameValues]]:
        """The values of every (row, frame) of the batch, computing the frames not held."""
        cfg = self.model.config
        check_batch(batch, cfg)
        b, t, _, w, _ = batch.frames.shape
        box_scale = cfg.input_size / w
        keys = self._keys(batch, box_scale)
        todo: dict[bytes, tuple[int, int]] = {}
        for i in range(b):
            for j in range(t):
                k = keys[i][j]
                if k in self._values or k in todo:
                    continue
                todo[k] = (i, j)
        self.frames_computed += len(todo)
        self.frames_reused += b * t - len(todo)
        fresh: dict[bytes, FrameValues] = {}
        items = list(todo.items())
        for start in range(0, len(items), self.frames_per_forward):
            part = items[start:start + self.frames_per_forward]
            fresh.update(zip((k for k, _ in part), self._compute(batch, [ij for _, ij in part], box_scale)))
        values = [[fresh[k] if k in fresh else self._recall(k) for k in row] for row in keys]
        for k, v in fresh.items():
            self._remember(k, v)
        return values

    # -- per frame ---------------------------------------------------------------------
    def _keys(self, batch: WindowBatch, box_scale: float) -> list[list[bytes]]:
        """A digest of every per-frame input of each (row, frame).

        sha256, which is as trustworthy as any digest and 2-4x faster than blake2b where
        the CPU has SHA instructions; a mask without a hole (most cells) is hashed as a marker
        instead of its 4 bytes a pixel.  Hashing every cell this way is cheaper than finding
        the cells equal to another first (bench/bench_frame_keys.py)."""
        arrays = [getattr(batch, name).detach().cpu() for name in FRAME_INPUTS]
        tag = f"{batch.frames.shape[2:]}/{box_scale!r}/{self.model.intention_fc.weight.dtype}".encode()
        b, t = batch.frames.shape[:2]
        cells = [a.reshape(b * t, -1).numpy() for a in arrays]           # (B*T, values of one cell) each
        dtypes = [str(a.dtype).encode() for a in arrays]
        mask_at = FRAME_INPUTS.index("mask")
        no_hole = (cells[mask_at] == 1).all(axis=1).tolist()
        keys = []
        for c in range(b * t):
            h = hashlib.sha256(tag)
            for k, values in enumerate(cells):
                h.update(dtypes[k])
                h.update(b"no hole" if k == mask_at and no_hole[c] else values[c].data)
            keys.append(h.digest())
        return [keys[i * t:(i + 1) * t] for i in range(b)]

    def _compute(self, batch: WindowBatch, cells: list[tuple[int, int]], box_scale: float) -> list[FrameValues]:
        """The per-frame values of batch cells [(row, frame)], one backbone forward."""
        model = self.model
        rows = torch.tensor([i for i, _ in cells])
        steps = torch.tensor([j for _, j in cells])
        device = model.intention_fc.weight.device

        def pick(name: str) -> torch.Tensor:
            return getattr(batch, name)[rows, steps].to(device)

        x, m = model.frame_inputs(pick("frames"), pick("mask"))            # (F,3,S,S), (F,1,S,S)
        video = lambda v: v.permute(1, 0, 2, 3).unsqueeze(0)              # noqa: E731  (F,C,h,w) -> (1,C,F,h,w)
        feats = model.backbone(video(x), video(m), use_cache=False)
        x3, m3 = feats["mixed_3c"], feats["mask_3c"]                      # (1,C3,F,h,w), (1,1,F,h,w)
        frame_maps = lambda v: v[0].permute(1, 0, 2, 3)                   # noqa: E731  -> (F,C,h,w)
        thing_map = frame_maps(model.thing_proj(x3) * m3)
        stuff_map = frame_maps(model.stuff_proj(x3) * m3) if model.stuff_graph is not None else None
        boxes = pick("node_box").to(thing_map.dtype) * box_scale
        ego, attention, nodes = model.frame_graphs(thing_map, stuff_map, boxes, pick("node_valid"), pick("thing_adj"),
                                            pick("stuff_mask"), pick("stuff_adj"))
        z = model.intention_conv(feats["mixed_5c"])                        # (1,I,F,1,1)
        share = feats["mask_5c"]                                          # (1,1,F,1,1)
        intention_sum = (z * share).sum(dim=(3, 4))[0].T                  # (F,I)
        share = share.sum(dim=(3, 4))[0, 0]                               # (F,)
        keep_nodes = model.risk_head is not None     # only the single-shot risk head reads them
        return [FrameValues(ego[f].clone(), attention[f].clone(), intention_sum[f].clone(), share[f].clone(),
                            nodes[f].clone() if keep_nodes else None)
                for f in range(len(cells))]

    # -- per window ----------------------------------------------------------------------
    def _head(self, values: list[list[FrameValues]], batch: WindowBatch) -> ModelOutput:
        """The temporal and intention heads (and the single-shot risk head) over each row's frames
        (model.forward_features)."""
        stack = lambda name: torch.stack([torch.stack([getattr(v, name) for v in row]) for row in values])  # noqa: E731
        intention = stack("intention_sum").sum(dim=1) / stack("valid_share").sum(dim=1, keepdim=True).clamp_min(1e-6)
        model = self.model
        nodes = stack("nodes") if model.risk_head is not None else None
        return model.graph_head(stack("ego"), stack("attention"), intention, model.intention_fc(model.drop(intention)),
                                nodes, batch)

    def _recall(self, key: bytes) -> FrameValues:
        self._values.move_to_end(key)
        return self._values[key]

    def _remember(self, key: bytes, value: FrameValues) -> None:
        if key in self._values or value.nbytes > self.max_bytes:
            return
        self._values[key] = value
        self._used += value.nbytes
        while self._used > self.max_bytes:
            _, old = self._values.popitem(last=False)
            self._used -= old.nbytes
