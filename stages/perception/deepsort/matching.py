"""Association for Deep SORT: cost matrices, gating, Hungarian matching, the cascade.

All functions work on index lists into a list of tracks and a list of
detections so the tracker can run the cascade on subsets.  A cost above the
level's threshold (or a gated pair, set to GATED) is never matched: costs are
clipped just above the threshold before `linear_sum_assignment`, and any
assignment still above the threshold is rejected afterwards.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from stages.perception.deepsort.kalman import CHI2INV95, KalmanFilter

GATED = 1e5  # cost of an infeasible pair

Matches = list[tuple[int, int]]  # (track index, detection index)
CostFn = Callable[[Sequence[int], Sequence[int]], np.ndarray]  # -> (len(tracks), len(dets))


def iou_xyxy(box: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """IoU (M,) of one xyxy box (4,) against candidates (M, 4)."""
    candidates = np.asarray(candidates, dtype=float).reshape(-1, 4)
    ix1 = np.maximum(box[0], candidates[:, 0])
    iy1 = np.maximum(box[1], candidates[:, 1])
    ix2 = np.minimum(box[2], candidates[:, 2])
    iy2 = np.minimum(box[3], candidates[:, 3])
    inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (candidates[:, 2] - candidates[:, 0]) * (candidates[:, 3] - candidates[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-12)


def cosine_distance(samples: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Smallest cosine distance (M,) of each feature (M, D) to a gallery of samples (S, D).

    Both sides are L2-normalised here, so callers may pass raw features.
    """
    a = samples / np.maximum(np.linalg.norm(samples, axis=1, keepdims=True), 1e-12)
    b = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
    return np.min(1.0 - a @ b.T, axis=0)


def min_cost_matching(
    cost_fn: CostFn, max_distance: float, track_indices: Sequence[int], detection_indices: Sequence[int]
) -> tuple[Matches, list[int], list[int]]:
    """Hungarian assignment on one cost matrix; pairs above ``max_distance`` stay unmatched.

    Returns (matches, unmatched track indices, unmatched detection indices).
    """
    from scipy.optimize import linear_sum_assignment  # where tracking runs, not to declare the stage

    track_indices, detection_indices = list(track_indices), list(detection_indices)
    if not track_indices or not detection_indices:
        return [], track_indices, detection_indices
    cost = np.array(cost_fn(track_indices, detection_indices), dtype=float)
    cost[cost > max_distance] = max_distance + 1e-5
    rows, cols = linear_sum_assignment(cost)
    matches: Matches = []
    matched_rows, matched_cols = set(), set()
    for r, c in zip(rows, cols):
        if cost[r, c] > max_distance:
            continue
        matches.append((track_indices[r], detection_indices[c]))
        matched_rows.add(r)
        matched_cols.add(c)
    unmatched_tracks = [t for i, t in enumerate(track_indices) if i not in matched_rows]
    unmatched_dets = [d for j, d in enumerate(detection_indices) if j not in matched_cols]
    return matches, unmatched_tracks, unmatched_dets


def matching_cascade(
    cost_fn: CostFn,
    max_distance: float,
    cascade_depth: int,
    tracks: Sequence,
    track_indices: Sequence[int],
    detection_indices: Sequence[int],
) -> tuple[Matches, list[int], list[int]]:
    """Match tracks level by level, most recently seen first (Deep SORT's cascade).

    Level l holds tracks with ``time_since_update == 1 + l``; a track that has
    been lost for longer cannot steal a detection from a fresher one.
    """
    unmatched_dets = list(detection_indices)
    matches: Matches = []
    for level in range(cascade_depth):
        if not unmatched_dets:
            break
        level_tracks = [k for k in track_indices if tracks[k].time_since_update == 1 + level]
        if not level_tracks:
            continue
        level_matches, _, unmatched_dets = min_cost_matching(cost_fn, max_distance, level_tracks, unmatched_dets)
        matches += level_matches
    matched = {k for k, _ in matches}
    unmatched_tracks = [k for k in track_indices if k not in matched]
    return matches, unmatched_tracks, unmatched_dets


def gate_cost_matrix(
    kf: KalmanFilter,
    cost: np.ndarray,
    tracks: Sequence,
    measurements: np.ndarray,
    track_indices: Sequence[int],
    detection_indices: Sequence[int],
    only_position: bool = False,
) -> np.ndarray:
    """Set cost to GATED where the Mahalanobis distance exceeds the chi2 0.95 quantile.

    ``measurements`` is (N, 4) xyah for all detections; cost is (len(tracks), len(dets)).
    """
    threshold = CHI2INV95[2 if only_position else 4]
    chosen = measurements[list(detection_indices)]
    for row, k in enumerate(track_indices):
        d = kf.gating_distance(tracks[k].mean, tracks[k].cov, chosen, only_position)
        cost[row, d > threshold] = GATED
    return cost
