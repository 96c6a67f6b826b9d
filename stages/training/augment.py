"""Placebo holes for intervention augmentation (`train.params.augment: placebo`).

Paper Algorithm 1 removes one object from every eligible Go window and never
touches a Stop window, so "a hole means Go" is the easiest thing a model can
learn from it.  The placebo mode keeps Algorithm 1 and adds holes that carry
no information about the label:

* every Stop window that Algorithm 1 would have touched were it Go (more than
  one object among its valid nodes) gets, with the same probability
  ``augment_prob``, one placebo hole; so eligible windows get one hole each
  whatever their label;
* every window (Go or Stop, at least one object) gets, with probability
  ``placebo_prob``, a placebo hole (one per window at most), so a hole where
  there is no object is seen with both labels.

A placebo hole is the scoring placebo (stages/scoring/placebo.py): the boxes
of one of the window's own objects (drawn uniformly, as Algorithm 1 draws the
object it removes, so holes have the size and duration distribution of real
removals), translated to a place where they overlap no tracked box in any
frame.  A window where no clear place exists gets no hole.  Only the mask and
the pixels are cut; no node changes (there is no object to drop).
"""
from __future__ import annotations

import numpy as np
import torch

from schemas import labels as LS
from stages.driver_model.batch import WindowBatch
from stages.scoring.droid import object_boxes
from stages.scoring.placebo import placebo_boxes

AUGMENT_MODES = ("paper", "placebo")


def augment_mode(value) -> str | None:
    """`train.params.augment` as a mode: True / "paper" -> "paper", "placebo", False / "none" -> None."""
    if value is True or value == "paper":
        return "paper"
    if value is False or value in (None, "none"):
        return None
    if value == "placebo":
        return "placebo"
    raise ValueError(f"train.params.augment={value!r}: expected true, false, 'paper' or 'placebo'")


def choose_placebo_holes(batch: WindowBatch, rng: np.random.Generator, stop_prob: float,
                         any_prob: float) -> tuple[torch.Tensor, int]:
    """(B, T, 4) float32 hole boxes (model px, NaN = none) and the number of rows with a hole.

    Draw order is fixed per row (two uniforms, then the object and the placement) so the
    holes are a function of the step's rng and the batch alone.
    """
    B, T = batch.node_valid.shape[:2]
    holes = np.full((B, T, 4), np.nan, np.float32)
    h, w = batch.frames.shape[2:4]
    node_object = batch.node_object.detach().cpu().numpy()  # (B, T, N)
    node_valid = batch.node_valid.detach().cpu().numpy()
    node_box = batch.node_box.detach().cpu().numpy()
    object_id = None if batch.object_id is None else batch.object_id.detach().cpu().numpy()
    object_box = None if batch.object_box is None else batch.object_box.detach().cpu().numpy()
    made = 0
    for b in range(B):
        valid = node_valid[b] & (node_object[b] >= 0)  # Thing nodes, not the ego
        objects = np.unique(node_object[b][valid])
        u_stop, u_any = rng.random(), rng.random()
        is_stop = int(batch.response[b]) == LS.RESPONSE_STOP
        if not ((is_stop and len(objects) > 1 and u_stop < stop_prob) or (len(objects) and u_any < any_prob)):
            continue
        k = int(objects[int(rng.integers(len(objects)))])
        arrays = None if object_id is None else (object_id[b], object_box[b])
        own = object_boxes(node_object[b], node_valid[b], node_box[b], arrays, k)
        others, ok = node_box[b], valid
        if object_id is not None:  # every tracked box, also those outside the top-K nodes
            others = np.concatenate([others, object_box[b]], axis=1)
            ok = np.concatenate([ok, object_id[b] >= 0], axis=1)
        placebo = placebo_boxes(own, others, ok, w, h, rng)
        if placebo is None or not placebo.clear:
            continue  # never cut over an object
        holes[b] = placebo.boxes
        made += 1
    return torch.from_numpy(holes), made
