"""Offline tracklet stitching: link Deep SORT fragments that are one object.

Deep SORT is online: a track that goes unmatched for ``max_age`` steps is
deleted, and the object's next detection starts a new track.  Tracking here is
offline, so after the clip is tracked a fragment that ends can be linked to
one that starts later, as offline MOT methods do with tracklet association.

A link a -> b (a ends at frame e, b starts at frame s, e < s) is allowed when

  - the gap is short: s - e <= max_gap_s * fps;
  - the class is the same;
  - the motion is consistent both ways: a's last second of boxes, fitted
    with a straight line in (center x, center y, log height), predicts b's
    first box, and b's first second predicts a's last box backwards; the
    mean of the two center errors, in box heights, is at most
    ``max_center_error + center_error_per_s * gap seconds`` and the mean
    error in log height at most ``max_log_scale``;
  - the appearance agrees: cosine distance of the fragments' mean appearance
    features <= ``max_appearance_distance``.

Among allowed links the assignment (each fragment at most one successor and
one predecessor) minimises the sum of the three errors, each divided by its
gate (scipy's linear_sum_assignment).  Chains of links are objects.  Every
link goes forward in time, so the fragments of one object never share a
frame: stitching cannot merge two objects seen together.

Nothing here reads ground truth.  :func:`stitch_by_identity` is the oracle
the benchmark uses to measure what perfect stitching would buy; it groups
fragments by their true instance and is never a default.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_GATED = 1e6  # cost of a forbidden link (linear_sum_assignment needs finite costs)
_FIT_S = 1.0  # seconds of boxes at a fragment's end that the motion line is fitted to


@dataclass(frozen=True)
class StitchParams:
    max_gap_s: float = 4.0  # longest gap bridged, seconds (Deep SORT itself coasts 2 s)
    max_center_error: float = 1.0  # box heights, at zero gap
    center_error_per_s: float = 1.0  # box heights added per second of gap
    max_log_scale: float = 0.4  # |log(predicted height / observed height)|
    max_appearance_distance: float = 0.3  # cosine distance of mean appearance features
    fps: float = 3.0  # tracking rate: frame numbers are tracking steps

    def __post_init__(self) -> None:
        if self.max_gap_s < 0 or self.fps <= 0:
            raise ValueError(f"stitching: max_gap_s must be >= 0 and fps > 0, got {self}")


@dataclass(frozen=True)
class Fragment:
    """One Deep SORT track: its frames (increasing), boxes there, class and mean appearance."""

    frames: np.ndarray  # (n,) int64, strictly increasing tracking steps
    boxes: np.ndarray  # (n, 4) float xyxy px
    class_id: int
    feature: np.ndarray  # (D,) mean appearance feature (any scale; normalised here)

    @property
    def start(self) -> int:
        return int(self.frames[0])

    @property
    def end(self) -> int:
        return int(self.frames[-1])


def _cxcy_logh(boxes: np.ndarray) -> np.ndarray:
    """(n, 4) xyxy -> (n, 3) center x, center y, log height."""
    h = np.maximum(boxes[:, 3] - boxes[:, 1], 1e-3)
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, np.log(h)], axis=1)


def _extrapolate(frames: np.ndarray, states: np.ndarray, at: int) -> np.ndarray:
    """(3,) state at frame `at` from a straight-line fit of (n, 3) states over `frames`."""
    if len(frames) < 2:
        return states[-1] if at >= frames[-1] else states[0]
    t = frames.astype(float)
    slope, intercept = np.polyfit(t, states, 1)  # (3,), (3,)
    return intercept + slope * float(at)


def _normalise(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def link_cost(a: Fragment, b: Fragment, params: StitchParams) -> float | None:
    """Cost of linking a -> b: the center, log-scale and appearance errors, each divided by its gate,
    summed; None where a gate forbids the link."""
    gap = b.start - a.end
    if gap <= 0 or gap > params.max_gap_s * params.fps + 1e-9 or a.class_id != b.class_id:
        return None
    k = max(2, int(round(_FIT_S * params.fps)))
    sa, sb = _cxcy_logh(a.boxes[-k:]), _cxcy_logh(b.boxes[:k])
    fwd = _extrapolate(a.frames[-k:], sa, b.start)  # a predicts b's first box
    bwd = _extrapolate(b.frames[:k], sb, a.end)  # b predicts a's last box
    h_b, h_a = np.exp(sb[0, 2]), np.exp(sa[-1, 2])
    center = 0.5 * (np.hypot(*(fwd[:2] - sb[0, :2])) / h_b + np.hypot(*(bwd[:2] - sa[-1, :2])) / h_a)
    scale = 0.5 * (abs(fwd[2] - sb[0, 2]) + abs(bwd[2] - sa[-1, 2]))
    appearance = 1.0 - float(_normalise(a.feature) @ _normalise(b.feature))
    gate = params.max_center_error + params.center_error_per_s * gap / params.fps
    if center > gate or scale > params.max_log_scale or appearance > params.max_appearance_distance:
        return None
    return float(center / gate + scale / params.max_log_scale
                 + appearance / max(params.max_appearance_distance, 1e-9))


def stitch(fragments: list[Fragment], params: StitchParams = StitchParams()) -> np.ndarray:
    """(n,) int64 object index of each fragment, 0.. in order of the objects' first frames."""
    from scipy.optimize import linear_sum_assignment

    n = len(fragments)
    successor = np.full(n, -1, np.int64)
    if n > 1:
        cost = np.full((n, n), _GATED)
        for i, a in enumerate(fragments):
            for j, b in enumerate(fragments):
                c = link_cost(a, b, params) if i != j else None
                if c is not None:
                    cost[i, j] = c
        rows, cols = linear_sum_assignment(cost)
        for i, j in zip(rows, cols):
            if cost[i, j] < _GATED:
                successor[i] = j
    return _chains(successor, [f.start for f in fragments])


def _chains(successor: np.ndarray, starts: list[int]) -> np.ndarray:
    """Object index per fragment from a successor array (links form disjoint forward chains)."""
    n = len(successor)
    has_pred = np.zeros(n, bool)
    has_pred[successor[successor >= 0]] = True
    heads = sorted((i for i in range(n) if not has_pred[i]), key=lambda i: (starts[i], i))
    obj = np.full(n, -1, np.int64)
    for o, head in enumerate(heads):
        i = head
        while i >= 0 and obj[i] < 0:
            obj[i] = o
            i = successor[i]
    return obj


def majority_instance(instance_ids: np.ndarray) -> int:
    """The most frequent true instance (>= 0) of a fragment's detections (ties: smaller id), -1 if none."""
    ids = np.asarray(instance_ids, np.int64)
    values, counts = np.unique(ids[ids >= 0], return_counts=True)
    return int(values[np.argmax(counts)]) if len(values) else -1


def stitch_by_identity(instance_ids: list[np.ndarray], starts: list[int]) -> np.ndarray:
    """Oracle: (n,) object index grouping fragments by the majority true instance of their detections.

    The majority is taken over true detections (instance >= 0; ties to the smaller id); a fragment
    of false positives only stays alone.
    """
    majority = [majority_instance(ids) for ids in instance_ids]
    order = sorted(range(len(starts)), key=lambda i: (starts[i], i))
    obj = np.full(len(starts), -1, np.int64)
    by_instance: dict[int, int] = {}
    next_obj = 0
    for i in order:
        key = majority[i]
        if key >= 0 and key in by_instance:
            obj[i] = by_instance[key]
            continue
        obj[i] = next_obj
        if key >= 0:
            by_instance[key] = next_obj
        next_obj += 1
    return obj
