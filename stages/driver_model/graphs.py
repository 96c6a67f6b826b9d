"""Node features and the Ego-Thing / Ego-Stuff graphs (paper §4.2, docs/MODEL.md).

Node features (per graph step t, i.e. per sampled frame at temporal stride 1):
* Thing nodes and the ego: RoIAlign (torchvision.ops.roi_align, aligned=True, adaptive
  sampling so a frame-size ego box samples every feature cell) of the
  1x1-projected Mixed_3c map on the node box, then a max pool over the roi grid -> (D,).
  The ego's box is the whole frame (slot 0 of the batch).
* Stuff nodes: MaskAlign = masked mean of the Stuff-projected map under the class mask
  downsampled to the feature grid (area interpolation, so 28x28 masks on a 14x14 map
  become fractional weights).

Relation (Ego-Thing, eq. 1-2):  G(i,j) = f_s(i,j) exp(f_a(i,j)) / sum_j f_s exp(f_a),
f_a = (w x_i)^T (w' x_j) / sqrt(D).  f_s is the batch's spatial indicator (computed by
the `graphs` stage from 3D positions, mu there) between valid nodes; `use_spatial=False`
makes it 1 between valid nodes.  The diagonal is always kept (self-loops), so no row is
empty even for an invalid node.  G is computed once from the projected features X^0 and
shared by the GCN layers, as eq. 5 writes it (one G for all l).

GCN (eq. 5): X^{l+1} = G X^l W^l + X^l, LayerNorm + ReLU between layers.

Ego-Stuff graph: nodes = [ego, stuff_1..S]; edges ego<->stuff_s where the batch's
stuff_adj is 1 and the class is present, no stuff<->stuff edges, self-loops.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import roi_align


def roi_max_features(fmap: torch.Tensor, boxes: torch.Tensor, image_size: tuple[int, int],
                     roi_size: int) -> torch.Tensor:
    """fmap (M, D, h, w), boxes (M, N, 4) xyxy image px -> (M, N, D) max-pooled RoIAlign."""
    m, n = boxes.shape[:2]
    scale = fmap.shape[-1] / image_size[1]
    if abs(fmap.shape[-2] / image_size[0] - scale) > 1e-6:
        raise ValueError(f"feature map {tuple(fmap.shape[-2:])} and image {image_size} differ in aspect")
    idx = torch.arange(m, device=boxes.device, dtype=boxes.dtype).repeat_interleave(n)
    rois = torch.cat([idx[:, None], boxes.reshape(-1, 4)], dim=1)          # (M*N, 5)
    pooled = roi_align(fmap, rois, output_size=roi_size, spatial_scale=scale,
                       sampling_ratio=-1, aligned=True)                     # (M*N, D, r, r)
    return pooled.amax(dim=(2, 3)).view(m, n, -1)


def mask_align(fmap: torch.Tensor, masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """fmap (M, D, h, w), masks (M, S, 28, 28) in [0,1] -> features (M, S, D), present (M, S).

    Masked mean; a class with no pixel on the grid gets a zero feature and present False.
    """
    h, w = fmap.shape[-2:]
    if masks.shape[-2:] != (h, w):
        masks = F.interpolate(masks, size=(h, w), mode="area")
    area = masks.sum(dim=(2, 3))                                            # (M, S)
    feats = torch.einsum("mshw,mdhw->msd", masks, fmap) / area.clamp_min(1e-6)[..., None]
    return feats, area > 1e-6


class Relation(nn.Module):
    """Masked appearance softmax: f_a with learned w, w'; f_s as an edge indicator."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.w = nn.Linear(d, d, bias=False)
        self.w_prime = nn.Linear(d, d, bias=False)
        self.scale = 1.0 / math.sqrt(d)

    def forward(self, x: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
        """x (M, N, D), edges (M, N, N) bool (diagonal forced on) -> G (M, N, N), rows sum 1."""
        n = x.shape[1]
        eye = torch.eye(n, dtype=torch.bool, device=x.device)
        edges = edges | eye
        logits = torch.einsum("mid,mjd->mij", self.w(x), self.w_prime(x)) * self.scale
        logits = logits.masked_fill(~edges, float("-inf"))
        return torch.softmax(logits, dim=-1)                               # exp(-inf) = 0


class ResidualGCN(nn.Module):
    """X^{l+1} = G X^l W^l + X^l, LayerNorm + ReLU between layers."""

    def __init__(self, d: int, layers: int) -> None:
        super().__init__()
        self.weights = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(layers))
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(layers - 1))

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        for l, w in enumerate(self.weights):
            x = torch.bmm(g, w(x)) + x                                       # (M, N, D)
            if l < len(self.norms):
                x = torch.relu(self.norms[l](x))
        return x


class EgoThingGraph(nn.Module):
    """x (M, N, D) node features (slot 0 = ego), valid (M, N) bool, adj (M, N, N) in {0,1}
    -> (updated ego (M, D), G (M, N, N))."""

    def __init__(self, d: int, layers: int, use_spatial: bool = True) -> None:
        super().__init__()
        self.relation = Relation(d)
        self.gcn = ResidualGCN(d, layers)
        self.use_spatial = use_spatial

    def forward(self, x: torch.Tensor, valid: torch.Tensor, adj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x * valid[..., None]                        # invalid nodes carry nothing
        edges = valid[:, :, None] & valid[:, None, :]
        if self.use_spatial:
            edges = edges & (adj > 0.5)
        g = self.relation(x, edges)
        return self.gcn(x, g)[:, 0], g


class EgoStuffGraph(nn.Module):
    """ego (M, D), stuff (M, S, D), edge (M, S) bool -> updated ego (M, D)."""

    def __init__(self, d: int, layers: int) -> None:
        super().__init__()
        self.relation = Relation(d)
        self.gcn = ResidualGCN(d, layers)

    def forward(self, ego: torch.Tensor, stuff: torch.Tensor, edge: torch.Tensor) -> torch.Tensor:
        m, s = edge.shape
        x = torch.cat([ego[:, None], stuff * edge[..., None]], dim=1)       # (M, 1+S, D)
        edges = torch.zeros(m, s + 1, s + 1, dtype=torch.bool, device=edge.device)
        edges[:, 0, 1:] = edge                                               # ego <- stuff
        edges[:, 1:, 0] = edge                                               # stuff <- ego
        return self.gcn(x, self.relation(x, edges))[:, 0]
