"""Driver attention from user-supplied saliency maps (paper Table 4, "Driver's Attention Prediction").

The paper runs a driver-attention model trained on BDD-A gaze (Xia et al., ACCV 2018)
and picks the object whose region gets the highest average attention.  No such model
can be had here, so the maps come from files the user writes with their own model:

    {saliency_dir}/{clip_id}.npy   float array (F, H, W), F = the clip's sampled frames
                                   (the `frames` artifact's index, 3 fps by default), one
                                   map per sampled frame covering the whole source frame at
                                   any H x W; values >= 0 (any scale), finite.

Read with ``allow_pickle=False``.  A tracklet's score is the map's mean inside its box
at the box's frame (``reduce="mean"``, the paper's "average attention weight of every
detected object region"), or the map's share inside the box (``"mass"``: the sum inside
over the sum of the map).  Boxes are in source px and are scaled to map px per axis;
every map pixel the box touches counts (as intervention rasterises boxes).
"""
from __future__ import annotations

import math
import os

import numpy as np

REDUCTIONS = ("mean", "mass")


class SaliencyError(ValueError):
    """Saliency maps that cannot be used; the message names the file and what is wrong."""


def saliency_path(saliency_dir: str, clip_id: str) -> str:
    return os.path.join(saliency_dir, f"{clip_id}.npy")


def load_saliency(saliency_dir: str, clip_id: str, n_frames: int) -> np.ndarray:
    """The clip's (F, H, W) float32 maps, checked against the clip's sampled frame count."""
    path = saliency_path(saliency_dir, clip_id)
    if not os.path.isfile(path):
        raise SaliencyError(f"clip {clip_id}: no driver-attention maps at {path} (score.params.saliency_dir "
                            f"needs one {{clip_id}}.npy per scored clip)")
    try:
        maps = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise SaliencyError(f"clip {clip_id}: {path} is not a readable .npy array ({exc})") from exc
    if maps.ndim != 3 or maps.shape[0] != n_frames or min(maps.shape[1:]) < 1:
        raise SaliencyError(f"clip {clip_id}: {path} has shape {maps.shape}; expected (F={n_frames}, H, W), "
                            f"one map per sampled frame")
    if not np.issubdtype(maps.dtype, np.number):
        raise SaliencyError(f"clip {clip_id}: {path} has dtype {maps.dtype}; expected numbers")
    maps = maps.astype(np.float32, copy=False)
    if not np.isfinite(maps).all() or (maps < 0).any():
        raise SaliencyError(f"clip {clip_id}: {path} has negative or non-finite values")
    return maps


def box_saliency(maps: np.ndarray, frames: np.ndarray, boxes_source: np.ndarray, source_size, reduce: str = "mean"
                 ) -> np.ndarray:
    """(n,) score of each box: maps (F, H, W), frames (n,) sampled index of each box's frame,
    boxes_source (n, 4) xyxy source px, source_size (W, H)."""
    if reduce not in REDUCTIONS:
        raise SaliencyError(f"saliency reduce must be one of {REDUCTIONS}, got {reduce!r}")
    _, h, w = maps.shape
    sx, sy = w / float(source_size[0]), h / float(source_size[1])
    out = np.zeros(len(frames), np.float32)
    for i, (f, box) in enumerate(zip(frames, np.asarray(boxes_source, np.float64))):
        x1 = int(math.floor(min(max(box[0] * sx, 0.0), w)))
        y1 = int(math.floor(min(max(box[1] * sy, 0.0), h)))
        x2 = int(math.ceil(min(max(box[2] * sx, 0.0), w)))
        y2 = int(math.ceil(min(max(box[3] * sy, 0.0), h)))
        region = maps[int(f), y1:y2, x1:x2]
        if region.size == 0:
            continue
        if reduce == "mean":
            out[i] = float(region.mean())
        else:
            total = float(maps[int(f)].sum())
            out[i] = float(region.sum()) / total if total > 0 else 0.0
    return out
