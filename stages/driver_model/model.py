"""`DriverModel`: partial-conv I3D -> Ego-Thing / Ego-Stuff graphs -> projection head.

forward(batch: WindowBatch) -> ModelOutput, reading top-down:

1. frames (B,T,224,224,3) uint8 -> (B,3,T,S,S) in [-1,1] (pytorch-i3d's input range),
   resized to `input_size` (area) if smaller; the mask is resized conservatively (a pixel
   stays valid only if every source pixel was), boxes are scaled by the same factor.
2. I3D with the mask -> Mixed_3c (B,C3,T',S/8,S/8) + mask, Mixed_5c + mask.  The per-frame
   MobileNetV2 backbone (`backbone: mobilenet_v2`) returns the same keys: "mixed_3c" is the
   layer the graphs read (its `roi_block`), "mixed_5c" its top layer, one step per frame.
3. Intention representation = masked mean of a 1x1x1 conv on Mixed_5c -> (B, I);
   intention head Linear -> 12 classes.  This is all that stage 1 trains
   (`forward_backbone_intention`, `backbone_parameters`).
4. Per frame t (one graph per sampled frame, on that frame's boxes and masks, read from
   the Mixed_3c step that covers it: t // temporal stride): Thing/ego node features by
   RoIAlign + max pool on the 1x1-projected Mixed_3c (holes are 0 there), Stuff features
   by MaskAlign; Ego-Thing and Ego-Stuff GCNs; their updated ego features summed ->
   (B, T, D).  I3D+LSTM uses the ego (whole-frame) feature without graphs.
5. Head by variant: LSTM (gcn), LSTM + intention (gcn_multihead), TRN (gcn_trn, droid)
   -> Go/Stop logits.  The I3D variants skip the graphs: i3d_lstm (+ multi-head) runs a
   2-layer LSTM over the masked spatial mean of each Mixed_5c step (paper §7.2.2);
   pixel_attention / object_attention attend over the Mixed_3c grid / the Thing nodes
   (attention.py) and return their read-out per node (`readout`, (B, T, N)).

ego_attention is G(ego, j) of the Ego-Thing graph (one G shared by its layers, see
graphs.py), (B, T, N): a distribution over the valid nodes of each step (ego included
through its self-loop), 0 on invalid nodes; all zeros without an Ego-Thing graph.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Optional

import torch
import torch.nn.functional as F
from torch import nn

from .batch import WindowBatch
from .config import ModelConfig
from .attention import ObjectAttentionHead, PixelAttentionHead, box_mass
from .graphs import EgoStuffGraph, EgoThingGraph, mask_align, roi_max_features
from .i3d import I3DBackbone
from .single_shot import SingleShotRiskHead
from .trn import LSTMHead, TRNHead


class BatchShapeError(ValueError):
    """A WindowBatch whose shapes do not fit the model config."""


@dataclass
class ModelOutput:
    response_logits: torch.Tensor                  # (B, 2) [go, stop]
    intention_logits: torch.Tensor                 # (B, num_intentions)
    ego_attention: torch.Tensor                    # (B, T, N) G(ego, j), 0 on invalid nodes
    future_logits: Optional[torch.Tensor] = None   # (B, T, dec_steps, 2) TRN decoder per step, else None
    readout: Optional[torch.Tensor] = None         # (B, T', N) read-out per node, 0 on the ego and invalid
    #                                                nodes: the attention variants' per frame (T' = T), the
    #                                                single-shot risk head's at the last frame (T' = 1); else None

    @property
    def go_score(self) -> torch.Tensor:
        """(B,) P(go) = softmax(response_logits)[:, 0]."""
        return torch.softmax(self.response_logits.float(), dim=-1)[:, 0]


def build_backbone(config: ModelConfig) -> nn.Module:
    """The config's backbone; both return the same feature dict (i3d.py, mobilenet.py)."""
    if config.backbone == "mobilenet_v2":
        from .mobilenet import MobileNetV2Backbone
        return MobileNetV2Backbone(config.border, config.roi_block, config.freeze_backbone)
    backbone = I3DBackbone(config.width, config.temporal_stride_before_mixed3c, config.border, config.bn_momentum)
    if config.freeze_backbone:
        backbone.requires_grad_(False)
    return backbone


def check_batch(batch: WindowBatch, config: ModelConfig) -> None:
    b, t, h, w, c = batch.frames.shape
    expect = {
        "frames": ((b, config.frames, h, w, 3), batch.frames.shape),
        "mask": ((b, config.frames, h, w), batch.mask.shape),
        "node_box": ((b, config.frames, config.num_nodes, 4), batch.node_box.shape),
        "node_valid": ((b, config.frames, config.num_nodes), batch.node_valid.shape),
        "node_track_id": ((b, config.frames, config.num_nodes), batch.node_track_id.shape),
        "thing_adj": ((b, config.frames, config.num_nodes, config.num_nodes), batch.thing_adj.shape),
        "stuff_mask": ((b, config.frames, config.num_stuff) + tuple(batch.stuff_mask.shape[3:]),
                       batch.stuff_mask.shape),
        "stuff_adj": ((b, config.frames, config.num_stuff), batch.stuff_adj.shape),
    }
    for name, (want, got) in expect.items():
        if tuple(got) != tuple(want):
            raise BatchShapeError(
                f"WindowBatch.{name} has shape {tuple(got)}, the model config expects {tuple(want)} "
                f"(frames T={config.frames}, top_k K={config.top_k} -> N={config.num_nodes}, "
                f"num_stuff S={config.num_stuff})")
    if h != w or h < config.input_size:
        raise BatchShapeError(f"WindowBatch frames are {h}x{w}; the model needs square frames "
                              f">= input_size {config.input_size}")
    if batch.frames.dtype != torch.uint8:
        raise BatchShapeError(f"WindowBatch.frames must be uint8, got {batch.frames.dtype}")


class DriverModel(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        cfg = config
        self.backbone = build_backbone(cfg)
        c3, c5, d = self.backbone.channels_3c, self.backbone.channels_5c, cfg.d_model
        self.intention_conv = nn.Conv3d(c5, cfg.intention_dim, kernel_size=1)
        self.intention_fc = nn.Linear(cfg.intention_dim, cfg.num_intentions)
        self.drop = nn.Dropout(cfg.dropout)
        self.thing_proj = nn.Conv3d(c3, d, kernel_size=1)   # Thing + ego nodes
        self.thing_graph = EgoThingGraph(d, cfg.gcn_thing_layers, cfg.use_spatial) if cfg.graph_thing else None
        if cfg.graph_stuff:
            self.stuff_proj = nn.Conv3d(c3, d, kernel_size=1)
            self.stuff_graph = EgoStuffGraph(d, cfg.gcn_stuff_layers)
        else:
            self.stuff_proj, self.stuff_graph = None, None
        if cfg.head == "trn":
            self.head = TRNHead(d, cfg.intention_dim, cfg.trn_hidden, cfg.dec_steps,
                                cfg.num_responses, cfg.dropout)
        elif cfg.head == "pixel_attention":
            self.head = PixelAttentionHead(d, cfg.lstm_hidden, cfg.i3d_lstm_layers, cfg.num_responses, cfg.dropout)
        elif cfg.head == "object_attention":
            self.head = ObjectAttentionHead(d, cfg.lstm_hidden, cfg.i3d_lstm_layers, cfg.num_responses,
                                            cfg.dropout)
        elif cfg.reads_mixed_5c:
            self.head = LSTMHead(c5, cfg.lstm_hidden, cfg.num_responses,
                                 cfg.intention_dim if cfg.head == "multihead" else None, cfg.dropout,
                                 layers=cfg.i3d_lstm_layers)
        else:
            self.head = LSTMHead(d, cfg.lstm_hidden, cfg.num_responses,
                                 cfg.intention_dim if cfg.head == "multihead" else None, cfg.dropout)
        # built last, so that every module above is initialised as in a model without it
        self.risk_head = SingleShotRiskHead(d, cfg.single_shot_hidden) if cfg.single_shot else None

    def train(self, mode: bool = True) -> "DriverModel":
        super().train(mode)
        if self.config.freeze_backbone:     # a frozen backbone keeps its BatchNorm statistics
            self.backbone.eval()
        return self

    # -- parameter groups for the two training stages ---------------------------------
    def _backbone_modules(self) -> list[nn.Module]:
        return [self.backbone, self.intention_conv, self.intention_fc]

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        for m in self._backbone_modules():
            yield from m.parameters()

    def head_parameters(self) -> Iterator[nn.Parameter]:
        own = {id(p) for p in self.backbone_parameters()}
        return (p for p in self.parameters() if id(p) not in own)

    # -- forward pieces ----------------------------------------------------------------
    def _inputs(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor, float]:
        """-> x (B,3,T,S,S) in [-1,1], mask (B,1,T,S,S), box scale (model px per batch px)."""
        check_batch(batch, self.config)
        b, t, h, w, _ = batch.frames.shape
        s = self.config.input_size
        x, m = self.frame_inputs(batch.frames.reshape(b * t, h, w, 3), batch.mask.reshape(b * t, h, w))
        x = x.reshape(b, t, 3, s, s).permute(0, 2, 1, 3, 4).contiguous()   # (B,3,T,S,S)
        m = m.reshape(b, 1, t, s, s)              # (BT,1,S,S) and (B,1,T,S,S) share a layout
        return x, m, s / w

    def frame_inputs(self, frames: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames (F,H,W,3) uint8 and masks (F,H,W) -> x (F,3,S,S) in [-1,1], mask (F,1,S,S);
        each frame on its own."""
        f, h, w, _ = frames.shape
        dtype = self.intention_fc.weight.dtype
        s = self.config.input_size
        x = frames.permute(0, 3, 1, 2).to(dtype)   # (F,3,H,W) view order
        m = mask.to(dtype).reshape(f, 1, h, w)
        if s != h:   # resize first: the affine normalisation commutes with area averaging
            x = F.interpolate(x, size=(s, s), mode="area")
            m = F.interpolate(m, size=(s, s), mode="area")
            m = (m >= 1.0 - 1e-4).to(dtype)   # any hole pixel under a target pixel makes a hole
        return x / 127.5 - 1.0, m

    def _intention(self, feats: dict[str, torch.Tensor]) -> torch.Tensor:
        z = self.intention_conv(feats["mixed_5c"])                            # (B,I,T5,h5,w5)
        m = feats["mask_5c"]
        return (z * m).sum(dim=(2, 3, 4)) / m.sum(dim=(2, 3, 4)).clamp_min(1e-6)   # (B, I)

    def forward_backbone_intention(self, batch: WindowBatch) -> torch.Tensor:
        """Stage 1: intention logits (B, num_intentions) from the backbone alone."""
        x, m, _ = self._inputs(batch)
        rep = self._intention(self.backbone(x, m))
        return self.intention_fc(self.drop(rep))

    def _ego_features(self, batch: WindowBatch, feats: dict[str, torch.Tensor],
                      box_scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> ego (B, T, D), ego_attention (B, T, N), node features (B, T, N, D): one graph per
        frame, on its own boxes."""
        cfg = self.config
        x3, m3 = feats["mixed_3c"], feats["mask_3c"]
        b, _, t3, fh, fw = x3.shape
        t = cfg.frames
        stride = cfg.temporal_stride_before_mixed3c
        if t3 * stride != t:
            raise BatchShapeError(f"Mixed_3c has {t3} steps for {t} frames at temporal "
                                  f"stride {stride}; frames must be divisible by the stride")
        step = torch.arange(t, device=x3.device) // stride            # feature step covering frame t

        def per_frame(f: torch.Tensor) -> torch.Tensor:                # (B,D,T3,h,w) -> (BT,D,h,w)
            return f[:, :, step].permute(0, 2, 1, 3, 4).reshape(b * t, f.shape[1], fh, fw)

        thing_map = per_frame(self.thing_proj(x3) * m3)                # holes stay 0
        stuff_map = per_frame(self.stuff_proj(x3) * m3) if self.stuff_graph is not None else None
        n = batch.node_box.shape[2]
        ego, attention, nodes = self.frame_graphs(
            thing_map, stuff_map, batch.node_box.to(thing_map.dtype).reshape(b * t, n, 4) * box_scale,
            batch.node_valid.reshape(b * t, n), batch.thing_adj.reshape(b * t, n, n),
            batch.stuff_mask.reshape(b * t, *batch.stuff_mask.shape[2:]), batch.stuff_adj.reshape(b * t, -1))
        return ego.view(b, t, -1), attention.view(b, t, n), nodes.view(b, t, n, -1)

    def frame_graphs(self, thing_map: torch.Tensor, stuff_map: Optional[torch.Tensor], boxes: torch.Tensor,
                     node_valid: torch.Tensor, thing_adj: torch.Tensor, stuff_mask: torch.Tensor,
                     stuff_adj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One graph per frame, each on its own inputs: the projected maps (F,D,h,w) (holes 0;
        `stuff_map` None without the Ego-Stuff graph), node boxes (F,N,4) in model px, node
        validity (F,N), Thing adjacency (F,N,N), stuff masks (F,S,28,28) and adjacency (F,S)
        -> ego (F,D), G(ego, j) (F,N) (zeros without the Ego-Thing graph), and the RoI node
        features (F,N,D) the graphs start from (what the single-shot risk head reads)."""
        cfg = self.config
        size = (cfg.input_size, cfg.input_size)
        f, n = node_valid.shape
        nodes = roi_max_features(thing_map, boxes, size, cfg.roi_size)   # (F,N,D)
        valid = node_valid.clone()
        valid[:, 0] = True                                            # slot 0 is the ego
        ego = torch.zeros_like(nodes[:, 0])
        attention = thing_map.new_zeros(f, n)
        if self.thing_graph is not None:
            ego_thing, g = self.thing_graph(nodes, valid, thing_adj)
            ego = ego + ego_thing
            attention = g[:, 0]
        if self.stuff_graph is not None:
            stuff, present = mask_align(stuff_map, stuff_mask.to(stuff_map.dtype))
            edge = present
            if cfg.use_spatial:
                edge = edge & (stuff_adj > 0.5)
            ego = ego + self.stuff_graph(nodes[:, 0], stuff, edge)
        return ego, attention, nodes

    def _mixed_5c_steps(self, feats: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, T5, C5): the masked spatial mean of each Mixed_5c step (I3D + LSTM's input)."""
        x5, m5 = feats["mixed_5c"], feats["mask_5c"]
        return ((x5 * m5).sum(dim=(3, 4)) / m5.sum(dim=(3, 4)).clamp_min(1e-6)).transpose(1, 2)

    def _pixel_attention(self, batch: WindowBatch, feats, box_scale: float):
        """-> logits, read-out (B, T, N): the last-step attention mass inside each node box per frame."""
        cfg = self.config
        x3, m3 = feats["mixed_3c"], feats["mask_3c"]
        grid = self.thing_proj(x3) * m3                                      # (B, D, T3, h, w)
        logits, alpha = self.head(grid, m3)                                  # alpha (B, T3, h, w)
        b, t = batch.node_box.shape[:2]
        step = torch.arange(t, device=alpha.device) // cfg.temporal_stride_before_mixed3c
        per_frame = alpha[:, step].reshape(b * t, *alpha.shape[2:])
        boxes = batch.node_box.to(alpha.dtype) * box_scale
        mass = box_mass(per_frame, boxes.reshape(b * t, -1, 4), cfg.input_size).view(b, t, -1)
        return logits, self._node_readout(mass, batch)

    def _object_attention(self, batch: WindowBatch, feats, box_scale: float):
        cfg = self.config
        x3, m3 = feats["mixed_3c"], feats["mask_3c"]
        b, t, n = batch.node_valid.shape
        step = torch.arange(t, device=x3.device) // cfg.temporal_stride_before_mixed3c
        fmap = (self.thing_proj(x3) * m3)[:, :, step].permute(0, 2, 1, 3, 4)
        fmap = fmap.reshape(b * t, *fmap.shape[2:])
        boxes = batch.node_box.to(fmap.dtype) * box_scale
        nodes = roi_max_features(fmap, boxes.reshape(b * t, n, 4), (cfg.input_size, cfg.input_size), cfg.roi_size)
        logits, weights = self.head(nodes.view(b, t, n, -1), batch.node_valid)
        return logits, self._node_readout(weights, batch)

    @staticmethod
    def _node_readout(values: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
        valid = batch.node_valid.clone()
        valid[:, :, 0] = False                                               # the ego is not a candidate
        return torch.where(valid, values, torch.zeros_like(values))

    def forward(self, batch: WindowBatch) -> ModelOutput:
        x, m, box_scale = self._inputs(batch)
        return self.forward_features(batch, self.backbone(x, m), box_scale)

    def backbone_inputs(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor, float]:
        """-> x (B,3,T,S,S) in [-1,1], mask (B,1,T,S,S), box scale: what the backbone is fed."""
        return self._inputs(batch)

    def forward_features(self, batch: WindowBatch, feats: dict[str, torch.Tensor], box_scale: float) -> ModelOutput:
        """Everything after the backbone, from its feature dict (the incremental intervention
        path of stages/scoring/droid.py computes the features itself)."""
        cfg = self.config
        intention = self._intention(feats)                                    # (B, I)
        intention_logits = self.intention_fc(self.drop(intention))
        b, t, n = batch.node_valid.shape
        no_attention = intention.new_zeros(b, t, n)
        if cfg.head == "pixel_attention":
            response, readout = self._pixel_attention(batch, feats, box_scale)
            return ModelOutput(response, intention_logits, no_attention, None, readout)
        if cfg.head == "object_attention":
            response, readout = self._object_attention(batch, feats, box_scale)
            return ModelOutput(response, intention_logits, no_attention, None, readout)
        if cfg.reads_mixed_5c:
            return ModelOutput(self.head(self._mixed_5c_steps(feats), intention), intention_logits, no_attention)
        ego, attention, nodes = self._ego_features(batch, feats, box_scale)  # (B,T,D), (B,T,N), (B,T,N,D)
        return self.graph_head(ego, attention, intention, intention_logits, nodes, batch)

    def graph_head(self, ego: torch.Tensor, attention: torch.Tensor, intention: torch.Tensor,
                   intention_logits: torch.Tensor, nodes: Optional[torch.Tensor] = None,
                   batch: Optional[WindowBatch] = None) -> ModelOutput:
        """A graph variant's outputs from its per-frame ego features (B,T,D), ego attention
        (B,T,N), intention representation (B,I) and intention logits: the temporal head's; with
        the single-shot risk head also its read-out (B, 1, N) at the last frame, from the node
        features (B,T,N,D) and the batch's node objects."""
        future = None
        if isinstance(self.head, TRNHead):
            response, future = self.head(ego, intention)
        else:
            response = self.head(ego, intention)
        readout = None
        if self.risk_head is not None:
            if nodes is None or batch is None:
                raise ValueError("graph_head: the single-shot risk head needs the node features and the batch")
            readout = self.risk_head(nodes, attention, ego, batch.node_object.to(nodes.device),
                                     batch.node_valid.to(nodes.device))[:, None, :]
        return ModelOutput(response, intention_logits, attention, future, readout)

    @torch.no_grad()
    def risk_head_inputs(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(node features (B,T,N,D), ego attention (B,T,N), ego (B,T,D)) of a graph variant: what the
        single-shot risk head reads besides the batch's node objects (stages/training/distill.py)."""
        if not self.config.uses_graphs:
            raise ValueError(f"risk_head_inputs: variant {self.config.variant!r} has no graphs")
        x, m, box_scale = self._inputs(batch)
        ego, attention, nodes = self._ego_features(batch, self.backbone(x, m), box_scale)
        return nodes, attention, ego


def build_model(config: ModelConfig) -> DriverModel:
    return DriverModel(config)
