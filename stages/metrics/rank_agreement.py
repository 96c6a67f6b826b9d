"""How well one method's ranking of a window's candidates agrees with another's.

Used for the single-shot risk head against the causal inference it is distilled from
(stages/driver_model/single_shot.py): per window, over its candidates (risk_scores rows
with `candidate`),

- top-1 agreement: both methods pick (rank 1) the same object;
- Kendall's tau-b between their scores (scipy.stats.kendalltau), on windows with at least
  two candidates and both score vectors non-constant (otherwise tau is undefined).

Means carry a 95 % bootstrap interval resampled by window (stages/metrics/bootstrap.py):
on the one-frame-per-event sets a window is an event.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.stats import kendalltau

from schemas import scores as SC
from stages.metrics.bootstrap import mean_interval, resampling

WINDOW_KEY = [SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME]


@dataclass(frozen=True)
class RankAgreement:
    windows: int                  # windows with >= 2 candidates scored by both methods
    top1: float
    top1_lo: float
    top1_hi: float
    tau_windows: int              # of those, where tau is defined
    kendall_tau: float
    kendall_tau_lo: float
    kendall_tau_hi: float


def _interval(values: np.ndarray, groups: np.ndarray, seed: int) -> tuple[float, float, float]:
    if not len(values):
        return float("nan"), float("nan"), float("nan")
    lo, hi = mean_interval(values, resampling(groups, seed=seed))
    return float(np.mean(values)), float(lo[0]), float(hi[0])


def rank_agreement(risk: pd.DataFrame, method: str, reference: str = SC.METHOD_CAUSATION,
                   seed: int = 0) -> RankAgreement:
    """Agreement of `method` with `reference` over the windows of a risk_scores table (module note)."""
    cand = risk[risk[SC.COL_CANDIDATE] & risk[SC.COL_METHOD].isin([method, reference])]
    top1, taus, top1_window, tau_window = [], [], [], []
    for key, g in cand.groupby(WINDOW_KEY, sort=True):
        a = g[g[SC.COL_METHOD] == method].set_index(SC.COL_TRACK_ID)
        b = g[g[SC.COL_METHOD] == reference].set_index(SC.COL_TRACK_ID)
        tracks = a.index.intersection(b.index).sort_values()
        if len(tracks) < 2:
            continue
        a, b = a.loc[tracks], b.loc[tracks]
        top1.append(float(a[SC.COL_RANK].idxmin() == b[SC.COL_RANK].idxmin()))
        top1_window.append(f"{key[0]}/{key[1]}")
        sa, sb = a[SC.COL_RISK_SCORE].to_numpy(np.float64), b[SC.COL_RISK_SCORE].to_numpy(np.float64)
        if np.ptp(sa) > 0 and np.ptp(sb) > 0:
            taus.append(float(kendalltau(sa, sb).statistic))
            tau_window.append(f"{key[0]}/{key[1]}")
    t1 = _interval(np.asarray(top1), np.asarray(top1_window), seed)
    kt = _interval(np.asarray(taus), np.asarray(tau_window), seed)
    return RankAgreement(len(top1), *t1, len(taus), *kt)
