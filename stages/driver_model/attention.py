"""The attention baselines of paper Tables 2 and 4, built into I3D + LSTM (paper §7.2.2).

* `PixelAttentionHead` (Kim & Canny, ICCV 2017, soft spatial attention): at each
  feature step t, a score per cell of the feature grid from the cell's feature and
  the recurrent state, alpha_t = softmax over the cells (holes excluded), the
  attention-weighted feature sum feeds a 2-layer LSTM whose last state predicts
  Go/Stop.  The grid is the 1x1-projected Mixed_3c map (the layer the DROID graphs
  read; at tiny's 96 px Mixed_5c is 3x3, too coarse to tell objects apart).  An
  object's read-out is the attention mass of the last step inside its box
  (`box_mass`: each cell weighted by the fraction of it the box covers).  Kim et
  al.'s entropy penalty on alpha is not used: the paper's re-implementation does
  not mention it.
* `ObjectAttentionHead` (Wang et al., ICRA 2019, object-centric policies): per frame,
  a weight per valid Thing node, a_j = softmax_j(v^T tanh(W_o o_j + W_g g_t)), and
  the step input [g_t, sum_j a_j o_j] to a 2-layer LSTM; g_t is the whole-frame
  (ego box) feature, o_j the node features the graphs use.  Read-out = a_j of the
  last frame.

Both return (logits (B, 2), read-out (B, T, N)): the read-out is 0 on invalid nodes
and on the ego slot.
"""
from __future__ import annotations

import torch
from torch import nn


def box_mass(alpha: torch.Tensor, boxes: torch.Tensor, image_size: int) -> torch.Tensor:
    """alpha (M, h, w) summing to 1 over the grid, boxes (M, N, 4) xyxy image px -> (M, N)
    the mass inside each box; cell (i, j) covers [j*s, (j+1)*s) x [i*s, (i+1)*s), s = image/w."""
    m, h, w = alpha.shape
    sx, sy = image_size / w, image_size / h
    x0 = torch.arange(w, device=alpha.device, dtype=alpha.dtype) * sx
    y0 = torch.arange(h, device=alpha.device, dtype=alpha.dtype) * sy
    b = boxes.to(alpha.dtype)
    cover_x = ((torch.minimum(b[..., 2:3], x0 + sx) - torch.maximum(b[..., 0:1], x0)).clamp_min(0) / sx)   # (M,N,w)
    cover_y = ((torch.minimum(b[..., 3:4], y0 + sy) - torch.maximum(b[..., 1:2], y0)).clamp_min(0) / sy)   # (M,N,h)
    return torch.einsum("mnh,mnw,mhw->mn", cover_y, cover_x, alpha)


class PixelAttentionHead(nn.Module):
    """grid (B, D, T3, h, w) features, cell mask (B, 1, T3, h, w) -> logits, alpha (B, T3, h, w)."""

    def __init__(self, d: int, hidden: int, layers: int = 2, num_classes: int = 2, dropout: float = 0.1):
        super().__init__()
        self.hidden, self.layers = hidden, layers
        self.cells = nn.ModuleList([nn.LSTMCell(d if i == 0 else hidden, hidden) for i in range(layers)])
        self.att_x = nn.Conv2d(d, hidden, kernel_size=1)
        self.att_h = nn.Linear(hidden, hidden)
        self.att_v = nn.Conv2d(hidden, 1, kernel_size=1)
        self.classifier = nn.Linear(hidden, num_classes)
        self.drop = nn.Dropout(dropout)

    def forward(self, grid: torch.Tensor, cell_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, d, t, h, w = grid.shape
        state = [(grid.new_zeros(b, self.hidden), grid.new_zeros(b, self.hidden)) for _ in range(self.layers)]
        alphas = []
        for step in range(t):
            x = grid[:, :, step]                                                     # (B, D, h, w)
            e = self.att_v(torch.tanh(self.att_x(x) + self.att_h(state[-1][0])[:, :, None, None]))[:, 0]
            keep = cell_mask[:, 0, step] > 0.5
            keep = keep | ~keep.flatten(1).any(1)[:, None, None]     # an all-hole step attends uniformly
            e = e.masked_fill(~keep, float("-inf"))
            alpha = torch.softmax(e.flatten(1), dim=1).view(b, h, w)
            alphas.append(alpha)
            inp = torch.einsum("bdhw,bhw->bd", x, alpha)
            for i, cell in enumerate(self.cells):
                state[i] = cell(self.drop(inp), state[i])
                inp = state[i][0]
        return self.classifier(self.drop(state[-1][0])), torch.stack(alphas, dim=1)


class ObjectAttentionHead(nn.Module):
    """nodes (B, T, N, D) (slot 0 = ego/whole frame), valid (B, T, N) -> logits, weights (B, T, N)."""

    def __init__(self, d: int, hidden: int, layers: int = 2, num_classes: int = 2, dropout: float = 0.1):
        super().__init__()
        self.w_obj = nn.Linear(d, hidden)
        self.w_glob = nn.Linear(d, hidden)
        self.v = nn.Linear(hidden, 1)
        self.lstm = nn.LSTM(2 * d, hidden, num_layers=layers, batch_first=True)
        self.classifier = nn.Linear(hidden, num_classes)
        self.drop = nn.Dropout(dropout)

    def forward(self, nodes: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        glob, objs = nodes[:, :, 0], nodes[:, :, 1:]                                  # (B,T,D), (B,T,K,D)
        e = self.v(torch.tanh(self.w_obj(objs) + self.w_glob(glob)[:, :, None]))[..., 0]   # (B, T, K)
        ok = valid[:, :, 1:]
        # finite fill: a frame without objects must not make softmax NaN (its gradient would be too)
        weights = torch.softmax(e.masked_fill(~ok, -1e4), dim=-1) * ok   # a frame without objects: all 0
        context = torch.einsum("btk,btkd->btd", weights, objs)
        out, _ = self.lstm(self.drop(torch.cat([glob, context], dim=-1)))
        logits = self.classifier(self.drop(out[:, -1]))
        return logits, torch.cat([torch.zeros_like(weights[..., :1]), weights], dim=-1)
