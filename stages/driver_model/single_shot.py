"""The single-shot risk head (beyond the paper: §7.4 and §8 ask for a risk assessment that
needs no iterative causal inference).

DROID's causal inference runs the model 1 + N times per window: once as it is and once per
removed object.  This head predicts, in the same forward pass as the Go/Stop response, what
each removal would do: for every Thing node of the window's last (label) frame, the change
in P(go) that removing its object would cause, delta = go_removed - go_baseline.

Input per node n of the last frame (its object o), all from the graphs' per-frame inputs:

- its RoI feature at the last frame, and the max over the window's frames of its object's
  RoI features (the frames where o is a valid node): what it looks like now and at its most
  salient;
- its ego attention G(ego, n) at the last frame and the mean over the frames where o is a
  node, and the share of the window's frames it is a node in;
- the ego's graph feature at the last frame, alone and times the node's feature (how the
  node relates to what the ego sees).

A 3-layer MLP maps these to a scalar; the ego slot, invalid slots and slots without an
object get 0.  No dropout and no other randomness: the head draws no random numbers, so a
model with it trains its other modules exactly as without it (config.py).

Training (stages/training/distill.py) is distillation from the model's own causal
inference: the teacher of node n is the scoring code's delta of its object, so the recipe
needs no ground truth about causes and works on HDD as on SynthHDD.  The loss
(`distillation_loss`) is a listwise cross-entropy between the candidates' softmax of
teacher and student (what decides the pick) plus a squared error on delta (so that the
score keeps its P(go) meaning), both in units of the teacher's spread `tau`.
"""
from __future__ import annotations

import torch
from torch import nn


def last_frame_objects(node_object: torch.Tensor, node_valid: torch.Tensor) -> torch.Tensor:
    """(B, N) bool: the slots of the last frame that hold an object (valid, object id >= 0, not the ego)."""
    out = node_valid[:, -1] & (node_object[:, -1] >= 0)   # a new tensor: the batch is not written
    out[:, 0] = False
    return out


class SingleShotRiskHead(nn.Module):
    """nodes (B,T,N,D) RoI features, attention (B,T,N) G(ego, j), ego (B,T,D), node_object and
    node_valid (B,T,N) -> (B, N) predicted delta P(go) per last-frame node, 0 where no object."""

    def __init__(self, d: int, hidden: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.LayerNorm(4 * d + 3), nn.Linear(4 * d + 3, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        # the MLP predicts in units of the teacher's spread tau (distillation sets it): removals
        # move P(go) by 1e-4 .. 1e-1 depending on the model, an MLP's output starts near 1
        self.register_buffer("output_scale", torch.ones(()))

    def forward(self, nodes: torch.Tensor, attention: torch.Tensor, ego: torch.Tensor,
                node_object: torch.Tensor, node_valid: torch.Tensor) -> torch.Tensor:
        z = self.mlp(self.inputs(nodes, attention, ego, node_object, node_valid)).squeeze(-1)
        return z * self.output_scale * last_frame_objects(node_object, node_valid).to(nodes.dtype)

    @staticmethod
    def inputs(nodes: torch.Tensor, attention: torch.Tensor, ego: torch.Tensor, node_object: torch.Tensor,
               node_valid: torch.Tensor) -> torch.Tensor:
        """(B, N, 4D + 3): the features of each last-frame node (module note)."""
        _, t, n, _ = nodes.shape
        last_obj = node_object[:, -1]                                              # (B, N)
        thing = node_valid & (node_object >= 0)                                    # (B, T, M)
        # same[b, t, n, m]: slot m of frame t holds the object of last-frame slot n
        same = (node_object[:, :, None, :] == last_obj[:, None, :, None]) & thing[:, :, None, :]
        same = same & (last_obj >= 0)[:, None, :, None]
        present = same.any(-1)                                                     # (B, T, N)
        weights = same.to(nodes.dtype)
        track = torch.einsum("btnm,btmd->btnd", weights, nodes)                   # its feature per frame
        track = track.masked_fill(~present[..., None], float("-inf")).amax(dim=1)  # (B, N, D)
        track = torch.where(torch.isfinite(track), track, torch.zeros_like(track))
        g_track = torch.einsum("btnm,btm->btn", weights, attention)               # (B, T, N)
        count = present.sum(dim=1).to(nodes.dtype)                                # (B, N)
        g_mean = g_track.sum(dim=1) / count.clamp_min(1.0)
        last = nodes[:, -1]                                                       # (B, N, D)
        ego_last = ego[:, -1, None, :].expand_as(last)
        return torch.cat([last, track, ego_last, last * ego_last, attention[:, -1, :, None], g_mean[..., None],
                          (count / t)[..., None]], dim=-1)


def distillation_loss(student: torch.Tensor, teacher: torch.Tensor, candidates: torch.Tensor, tau: float,
                      squared_weight: float = 1.0) -> torch.Tensor:
    """Listwise cross-entropy of softmax(teacher / tau) against softmax(student / tau) over each
    row's candidates, plus `squared_weight` x the mean squared error (student - teacher) / tau over
    them; student, teacher (B, N), candidates (B, N) bool.  Rows with < 2 candidates add only
    the squared error (their ranking is given)."""
    if not bool(candidates.any()):
        return student.sum() * 0.0
    scale = 1.0 / tau
    neg = torch.finfo(student.dtype).min
    s = torch.where(candidates, student * scale, torch.full_like(student, neg))
    q = torch.where(candidates, teacher * scale, torch.full_like(teacher, neg))
    ranked = candidates.sum(dim=1) >= 2
    listwise = student.new_zeros(())
    if bool(ranked.any()):
        p = torch.softmax(q[ranked], dim=1)
        log_q = torch.log_softmax(s[ranked], dim=1)
        listwise = -(p * torch.where(candidates[ranked], log_q, torch.zeros_like(log_q))).sum(dim=1).mean()
    squared = (((student - teacher) * scale) ** 2)[candidates].mean()
    return listwise + squared_weight * squared
