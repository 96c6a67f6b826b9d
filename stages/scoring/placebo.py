"""Placebo control for DROID causal inference: remove a hole where there is no object.

A model that learned "a hole means Go" raises P(go) for any removal, so a large
Δ_k = go_removed_k − go_baseline says nothing by itself.  For each candidate k
we also remove a box of the same size, in the same frames, translated to a
place where no detected object is, and report Δ_k − Δ_placebo
(`causation_placebo`).

Where: one translation (dx, dy) for the whole window, so the placebo moves like
the object did.  Translations keep the box inside the frame in every frame it
is present; vertical offsets are tried from the smallest up (dy = 0 first: the
same image row is the same ground distance, so the hole covers the same kind of
scene), horizontal ones in a seeded random order.  The first translation whose
boxes overlap no valid Thing node (the removed object itself included) in any
frame is taken; if none is clear, the one with the least overlap area, and the
result says it is not clear.  Pure numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRID_STEPS = 24  # positions tried per axis


@dataclass(frozen=True)
class Placebo:
    boxes: np.ndarray   # (T, 4) float32 xyxy model px, NaN where the object is absent
    clear: bool         # no overlap with any object in any frame


def _overlap(boxes: np.ndarray, others: np.ndarray, others_ok: np.ndarray) -> float:
    """Total intersection area of boxes (T, 4) with others (T, M, 4) where others_ok (T, M)."""
    ix = np.minimum(boxes[:, None, 2], others[..., 2]) - np.maximum(boxes[:, None, 0], others[..., 0])
    iy = np.minimum(boxes[:, None, 3], others[..., 3]) - np.maximum(boxes[:, None, 1], others[..., 1])
    inter = np.clip(ix, 0, None) * np.clip(iy, 0, None)
    return float(np.where(others_ok, inter, 0.0).sum())


def placebo_boxes(own: np.ndarray, others: np.ndarray, others_ok: np.ndarray, width: int, height: int,
                  rng: np.random.Generator) -> Placebo | None:
    """The placebo boxes of one object (see module note).

    own (T, 4) its boxes (NaN rows where absent); others (T, M, 4) every Thing node box,
    others_ok (T, M) which are valid (the object's own boxes included).  None when the
    object is absent everywhere or too big to move anywhere inside the frame.
    """
    present = np.all(np.isfinite(own), axis=1)
    if not present.any():
        return None
    b = own[present].astype(np.float64)
    o, ok = others[present].astype(np.float64), others_ok[present] & np.all(np.isfinite(others[present]), -1)
    dx_lo, dx_hi = -b[:, 0].min(), width - b[:, 2].max()
    dy_lo, dy_hi = -b[:, 1].min(), height - b[:, 3].max()
    if dx_lo > dx_hi or dy_lo > dy_hi:
        return None
    dxs = np.unique(np.concatenate([np.linspace(dx_lo, dx_hi, GRID_STEPS), [0.0]]).clip(dx_lo, dx_hi))
    dys = np.unique(np.concatenate([np.linspace(dy_lo, dy_hi, GRID_STEPS), [0.0]]).clip(dy_lo, dy_hi))
    dys = dys[np.argsort(np.abs(dys), kind="stable")]
    best, best_cost = None, np.inf
    for dy in dys:
        for dx in rng.permutation(dxs):
            if dx == 0.0 and dy == 0.0:
                continue  # that is the object itself
            moved = b + np.array([dx, dy, dx, dy])
            cost = _overlap(moved, o, ok)
            if cost < best_cost:
                best, best_cost = (dx, dy), cost
            if cost == 0.0:
                break
        if best_cost == 0.0:
            break
    if best is None:
        return None
    out = np.full(own.shape, np.nan, np.float32)
    out[present] = (b + np.array([best[0], best[1], best[0], best[1]])).astype(np.float32)
    return Placebo(boxes=out, clear=best_cost == 0.0)
