"""Intervention: remove a tracklet from a window (paper §5, docs/MODEL.md) — ONE function for
training-time augmentation and for DROID scoring, so the two can never drift apart.

Removing object k from a window (an object is a tracklet, or several once fragments
are stitched; schemas/graphs.py, "Objects"), in every frame of the window:
* the partial-conv mask and the pixels are zeroed inside every box of k in that frame:
  its node boxes and its object boxes (the tracks' boxes, so also in the frames where
  it is not among the top-K nodes), so the backbone treats the region as a hole (not
  as a black object);
* its valid nodes are dropped from the graphs: node_valid False, track id EMPTY_TRACK_ID.
  Only valid nodes match: an empty slot never carries k.

Box rasterisation (boxes are xyxy in model px, continuous; pixel i covers [i, i+1)):
columns floor(x1) .. ceil(x2)-1 and rows floor(y1) .. ceil(y2)-1, after clamping to
[0, W] x [0, H] — every pixel the box touches is removed, none it does not touch.
The input batch is never modified.
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch

from schemas.graphs import EMPTY_TRACK_ID

from .batch import WindowBatch


def box_pixels(box: torch.Tensor, height: int, width: int) -> tuple[int, int, int, int]:
    """xyxy float box (model px) -> (x1, y1, x2, y2) integer pixel slice bounds."""
    x1, y1, x2, y2 = (float(v) for v in box)
    cx = lambda v: min(max(v, 0.0), float(width))   # noqa: E731
    cy = lambda v: min(max(v, 0.0), float(height))  # noqa: E731
    return (int(math.floor(cx(x1))), int(math.floor(cy(y1))),
            int(math.ceil(cx(x2))), int(math.ceil(cy(y2))))


def remove_tracklet(batch: WindowBatch, track_ids: torch.Tensor) -> WindowBatch:
    """For each row b, remove the object track_ids[b] (see module note), or every object of
    the row track_ids[b, :] at once (one copy of the batch however many are removed).

    track_ids: (B,) or (B, J) int64 object ids (= track ids until fragments are stitched); a
    negative id removes nothing.
    """
    track_ids = torch.as_tensor(track_ids, dtype=torch.int64)
    if track_ids.ndim == 1:
        track_ids = track_ids[:, None]
    if track_ids.ndim != 2 or track_ids.shape[0] != batch.batch_size:
        raise ValueError(f"remove_tracklet: track ids of shape {tuple(track_ids.shape)} for a batch of "
                         f"{batch.batch_size} (expected ({batch.batch_size},) or ({batch.batch_size}, J))")
    frames, mask = batch.frames.clone(), batch.mask.clone()
    valid, tid = batch.node_valid.clone(), batch.node_track_id.clone()
    node_object_id = None if batch.node_object_id is None else batch.node_object_id.clone()
    h, w = frames.shape[2:4]
    boxes = batch.node_box.detach().cpu()
    node_object = batch.node_object.detach().cpu()
    node_valid = batch.node_valid.detach().cpu()
    object_id = None if batch.object_id is None else batch.object_id.detach().cpu()
    object_box = None if batch.object_box is None else batch.object_box.detach().cpu()
    for b, row in enumerate(track_ids.tolist()):
        for k in row:
            if k < 0:
                continue
            hits = ((node_object[b] == k) & node_valid[b]).nonzero().tolist()     # [(t, n), ...]
            cuts = [boxes[b, t, n] for t, n in hits]
            for t, n in hits:
                valid[b, t, n] = False
                tid[b, t, n] = EMPTY_TRACK_ID
                if node_object_id is not None:
                    node_object_id[b, t, n] = EMPTY_TRACK_ID
            cut_frames = [t for t, _ in hits]
            if object_id is not None:
                for t, m in (object_id[b] == k).nonzero().tolist():
                    cuts.append(object_box[b, t, m])
                    cut_frames.append(t)
            for t, box in zip(cut_frames, cuts):
                x1, y1, x2, y2 = box_pixels(box, h, w)
                mask[b, t, y1:y2, x1:x2] = 0
                frames[b, t, y1:y2, x1:x2] = 0
    return replace(batch, frames=frames, mask=mask, node_valid=valid, node_track_id=tid,
                   node_object_id=node_object_id)


def remove_boxes(batch: WindowBatch, boxes: torch.Tensor) -> WindowBatch:
    """Zero the mask and pixels inside ``boxes`` (B, T, 4), or several per frame (B, T, J, 4),
    xyxy model px (NaN = nothing there), rasterised like a tracklet's box; nodes are left
    alone.  The placebo control of DROID scoring: a hole of an object's size where there is
    no object."""
    boxes = torch.as_tensor(boxes, dtype=torch.float32).detach().cpu()
    if boxes.ndim == 3:
        boxes = boxes[:, :, None]
    if boxes.ndim != 4 or boxes.shape[:2] != batch.mask.shape[:2] or boxes.shape[-1] != 4:
        raise ValueError(f"remove_boxes: boxes {tuple(boxes.shape)} for a batch of masks {tuple(batch.mask.shape)}"
                         " (expected (B, T, 4) or (B, T, J, 4))")
    frames, mask = batch.frames.clone(), batch.mask.clone()
    h, w = frames.shape[2:4]
    present = torch.isfinite(boxes).all(dim=-1)
    for b, t, j in present.nonzero().tolist():
        x1, y1, x2, y2 = box_pixels(boxes[b, t, j], h, w)
        mask[b, t, y1:y2, x1:x2] = 0
        frames[b, t, y1:y2, x1:x2] = 0
    return replace(batch, frames=frames, mask=mask)


def window_track_ids(window: WindowBatch) -> torch.Tensor:
    """Distinct object ids (>= 0) among the valid nodes of a one-window batch, sorted."""
    ids = window.node_object[0][window.node_valid[0]]
    return torch.unique(ids[ids >= 0], sorted=True)


def intervention_batch(window: WindowBatch) -> tuple[WindowBatch, torch.Tensor]:
    """(B=1 window) -> (1+N rows, track_ids (1+N,)): row 0 untouched (id -1), row i removes
    the i-th object of the window in ascending id order."""
    if window.batch_size != 1:
        raise ValueError(f"intervention_batch expects one window, got a batch of {window.batch_size}")
    ids = window_track_ids(window)
    track_ids = torch.cat([torch.tensor([-1], dtype=torch.int64, device=ids.device), ids.to(torch.int64)])
    return remove_tracklet(window.repeat(len(track_ids)), track_ids), track_ids
