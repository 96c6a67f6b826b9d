"""MOTA, IDF1 and HOTA of a tracking result, computed with TrackEval on in-memory data.

TrackEval's metric classes (`CLEAR`, `Identity`, `HOTA`) take one sequence as
a dict of per-timestep id arrays and gt x tracker similarity matrices; ids
must be contiguous 0..n-1, so both id sets are re-indexed here.  Similarity
is box IoU, as in TrackEval's MOT Challenge loader.  `trackeval` is a test /
evaluation dependency, imported only when this is called.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from stages.perception.deepsort.matching import iou_xyxy


def _reindex(ids_per_frame: Sequence[np.ndarray]) -> tuple[list[np.ndarray], int]:
    all_ids = np.unique(np.concatenate([np.asarray(i, np.int64) for i in ids_per_frame] or [np.zeros(0, np.int64)]))
    lookup = {int(v): k for k, v in enumerate(all_ids)}
    return [np.array([lookup[int(v)] for v in ids], dtype=int) for ids in ids_per_frame], len(all_ids)


def tracking_metrics(
    gt_ids: Sequence[np.ndarray],
    gt_boxes: Sequence[np.ndarray],
    tracker_ids: Sequence[np.ndarray],
    tracker_boxes: Sequence[np.ndarray],
) -> dict[str, float]:
    """Per-frame lists (length T) of ids (n,) and xyxy boxes (n, 4) -> {MOTA, IDF1, HOTA, ...}."""
    from trackeval.metrics import CLEAR, HOTA, Identity

    if not (len(gt_ids) == len(gt_boxes) == len(tracker_ids) == len(tracker_boxes)):
        raise ValueError("tracking_metrics: all four per-frame lists must have the same length")
    g_ids, n_g = _reindex(gt_ids)
    t_ids, n_t = _reindex(tracker_ids)
    sims = []
    for gb, tb in zip(gt_boxes, tracker_boxes):
        gb, tb = np.asarray(gb, float).reshape(-1, 4), np.asarray(tb, float).reshape(-1, 4)
        sims.append(np.stack([iou_xyxy(b, tb) for b in gb]) if len(gb) and len(tb) else np.zeros((len(gb), len(tb))))
    data = {
        "num_timesteps": len(gt_ids),
        "num_gt_ids": n_g,
        "num_tracker_ids": n_t,
        "num_gt_dets": int(sum(len(i) for i in g_ids)),
        "num_tracker_dets": int(sum(len(i) for i in t_ids)),
        "gt_ids": g_ids,
        "tracker_ids": t_ids,
        "similarity_scores": sims,
    }
    clear = CLEAR({"PRINT_CONFIG": False}).eval_sequence(data)
    ident = Identity({"PRINT_CONFIG": False}).eval_sequence(data)
    hota = HOTA().eval_sequence(data)
    return {
        "MOTA": float(clear["MOTA"]),
        "IDSW": int(clear["IDSW"]),
        "IDF1": float(ident["IDF1"]),
        "HOTA": float(np.mean(hota["HOTA"])),
        "DetA": float(np.mean(hota["DetA"])),
        "AssA": float(np.mean(hota["AssA"])),
        "num_gt_ids": n_g,
        "num_tracker_ids": n_t,
    }
