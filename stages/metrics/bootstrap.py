"""Bootstrap intervals resampled by event (pure numpy).

Frames of one Stop event are not independent draws (the same scene, often the
same risk object), so the resampling unit is the event: each replicate draws
events with replacement and takes every frame of a drawn event as many times
as it was drawn.  A statistic that is a mean over frames is then, per
replicate, ``(W @ sums) / (W @ counts)`` with W the (B, G) draw counts -- one
matrix product for all replicates.

Paired comparisons reuse the same W for both methods (the same frames, the
same draws), so the interval of a difference is the spread of the differences
of the replicates, not of two independent intervals.

Intervals are percentile intervals (2.5 % and 97.5 % for level 0.95).  With
fewer than two events an interval is (NaN, NaN): nothing to resample.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_REPLICATES = 1000
DEFAULT_LEVEL = 0.95


@dataclass(frozen=True)
class Resampling:
    """Draw counts of B replicates over G groups (events) and each row's group."""

    row_group: np.ndarray   # (F,) int, index into the groups
    weights: np.ndarray     # (B, G) int draw counts; each row sums to G

    @property
    def n_groups(self) -> int:
        return self.weights.shape[1]


def resampling(groups, replicates: int = DEFAULT_REPLICATES, seed: int = 0) -> Resampling:
    """Resample the distinct values of ``groups`` (F,) (any hashable labels) with replacement."""
    groups = np.asarray(groups)
    if groups.ndim != 1:
        raise ValueError(f"groups must be (F,), got {groups.shape}")
    _, row_group = np.unique(groups, return_inverse=True)
    row_group = row_group.reshape(-1)
    g = int(row_group.max()) + 1 if len(row_group) else 0
    rng = np.random.default_rng(seed)
    if g == 0 or replicates < 1:
        return Resampling(row_group, np.zeros((max(replicates, 0), g), np.int64))
    draws = rng.integers(0, g, size=(replicates, g))
    weights = np.zeros((replicates, g), np.int64)
    np.add.at(weights, (np.repeat(np.arange(replicates), g), draws.reshape(-1)), 1)
    return Resampling(row_group, weights)


def replicate_means(values, rs: Resampling) -> np.ndarray:
    """(B, K) per-replicate means over frames of ``values`` (F,) or (F, K)."""
    v = np.asarray(values, dtype=np.float64)
    squeeze = v.ndim == 1
    v = v.reshape(len(v), -1)
    sums = np.zeros((rs.n_groups, v.shape[1]))
    np.add.at(sums, rs.row_group, v)
    counts = np.bincount(rs.row_group, minlength=rs.n_groups).astype(np.float64)
    w = rs.weights.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (w @ sums) / (w @ counts)[:, None]
    return out[:, 0:1] if squeeze else out


def percentile_interval(replicates: np.ndarray, level: float = DEFAULT_LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) over axis 0 of (B, K) replicate statistics."""
    r = np.asarray(replicates, dtype=np.float64)
    if r.shape[0] == 0:
        nan = np.full(r.shape[1:], np.nan)
        return nan, nan
    alpha = (1.0 - level) / 2.0
    with np.errstate(invalid="ignore"):
        lo, hi = np.nanquantile(r, [alpha, 1.0 - alpha], axis=0)
    return lo, hi


def mean_interval(values, rs: Resampling, level: float = DEFAULT_LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the frame mean of ``values`` (F,) or (F, K); NaN with < 2 events."""
    v = np.asarray(values, dtype=np.float64)
    k = 1 if v.ndim == 1 else v.shape[1]
    if rs.n_groups < 2:
        nan = np.full(k, np.nan)
        return nan, nan
    return percentile_interval(replicate_means(v, rs), level)


def paired_difference_interval(values_a, values_b, rs: Resampling,
                               level: float = DEFAULT_LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(difference of means, lo, hi) of a − b over the same frames and the same draws."""
    a = np.asarray(values_a, dtype=np.float64)
    b = np.asarray(values_b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired values differ in shape: {a.shape} vs {b.shape}")
    diff = a - b
    point = np.atleast_1d(diff.mean(axis=0)) if len(diff) else np.full(1 if diff.ndim == 1 else diff.shape[1],
                                                                         np.nan)
    lo, hi = mean_interval(diff, rs, level)
    return point, lo, hi
