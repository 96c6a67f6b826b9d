"""Intervention fidelity: masking vs rendered removal vs re-simulation (schemas/fidelity.py).

Pure pandas / numpy over the FIDELITY_TABLE rows.  A statistic over pairs
(frame, object) or over frames gets a 95 % bootstrap interval resampled by
session: the frames of one session share a scene and often an object, so they
are not independent draws.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from schemas import fidelity as FI
from schemas import hdd_layout as HL
from stages.metrics.bootstrap import mean_interval, replicate_means, percentile_interval, resampling

FRAME_KEYS = [FI.COL_SESSION_ID, FI.COL_FRAME]


def _mean_and_interval(values: np.ndarray, sessions: np.ndarray, replicates: int, seed: int) -> tuple:
    keep = np.isfinite(values)
    values, sessions = values[keep], sessions[keep]
    if not len(values):
        return float("nan"), float("nan"), float("nan")
    lo, hi = mean_interval(values, resampling(sessions, replicates, seed))
    return float(values.mean()), float(lo[0]), float(hi[0])


def _put(out: dict, key: str, stat: tuple) -> None:
    out[key], out[key + FI.SUMMARY_LO], out[key + FI.SUMMARY_HI] = (round(v, 4) if np.isfinite(v) else None
                                                                       for v in stat)


def _frame_argmax(df: pd.DataFrame, column: str) -> pd.DataFrame:
    """Per frame with a finite value for some object: the instance with the highest P(go) and
    whether it is the risk object.  Ties go to the lower instance id."""
    ok = df[np.isfinite(df[column].to_numpy(float))]
    if not len(ok):
        return pd.DataFrame(columns=[*FRAME_KEYS, FI.COL_INSTANCE_ID, FI.COL_IS_RISK])
    ok = ok.sort_values([*FRAME_KEYS, column, FI.COL_INSTANCE_ID], ascending=[True, True, False, True])
    return ok.groupby(FRAME_KEYS, sort=True).head(1)[[*FRAME_KEYS, FI.COL_INSTANCE_ID, FI.COL_IS_RISK]]


def _delta_correlation(df: pd.DataFrame, column: str, replicates: int, seed: int) -> tuple:
    """Pearson r of (P(go) - baseline) with (rendered removal - baseline), resampled by session."""
    a = (df[column] - df[FI.COL_GO_BASELINE]).to_numpy(float)
    b = (df[FI.COL_GO_REMOVED_VIDEO] - df[FI.COL_GO_BASELINE]).to_numpy(float)
    keep = np.isfinite(a) & np.isfinite(b)
    a, b, sessions = a[keep], b[keep], df[FI.COL_SESSION_ID].to_numpy()[keep]
    if len(a) < 3 or a.std() == 0 or b.std() == 0:
        return float("nan"), float("nan"), float("nan")
    point = float(np.corrcoef(a, b)[0, 1])
    rs = resampling(sessions, replicates, seed)
    if rs.n_groups < 2:
        return point, float("nan"), float("nan")
    # per replicate: the weighted moments give r without materialising the resampled rows
    m = replicate_means(np.stack([a, b, a * a, b * b, a * b], 1), rs)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (m[:, 4] - m[:, 0] * m[:, 1]) / np.sqrt((m[:, 2] - m[:, 0] ** 2) * (m[:, 3] - m[:, 1] ** 2))
    lo, hi = percentile_interval(r[:, None])
    return point, float(lo[0]), float(hi[0])


def fidelity_summary(df: pd.DataFrame, replicates: int = 1000, seed: int = 0) -> dict:
    """The FIDELITY_SUMMARY object of FIDELITY_TABLE rows (see schemas/fidelity.py)."""
    frames = df.drop_duplicates(FRAME_KEYS)
    out = {FI.SUMMARY_FRAMES: int(len(frames)),
           FI.SUMMARY_BASELINE_STOP: round(float((frames[FI.COL_GO_BASELINE] < 0.5).mean()), 4) if len(frames)
           else None, FI.SUMMARY_INTERVENTIONS: {}}
    sessions = df[FI.COL_SESSION_ID].to_numpy()
    cause = (df[FI.COL_RESPONSE] == HL.RESPONSE_GO).to_numpy()
    reference = _frame_argmax(df, FI.COL_GO_REMOVED_VIDEO)
    for name, column in FI.INTERVENTIONS.items():
        go = df[column].to_numpy(float)
        stats: dict = {FI.SUMMARY_PAIRS: int(np.isfinite(go).sum())}
        _put(stats, FI.SUMMARY_MEAN_GO, _mean_and_interval(go, sessions, replicates, seed))
        flip = np.where(np.isfinite(go), (go >= 0.5).astype(float), np.nan)
        _put(stats, FI.SUMMARY_GO_WHEN_CAUSE, _mean_and_interval(flip[cause], sessions[cause], replicates, seed))
        _put(stats, FI.SUMMARY_GO_WHEN_NOT_CAUSE,
             _mean_and_interval(flip[~cause], sessions[~cause], replicates, seed))
        picks = _frame_argmax(df, column)
        _put(stats, FI.SUMMARY_PICKS_RISK, _mean_and_interval(picks[FI.COL_IS_RISK].to_numpy(float),
                                                             picks[FI.COL_SESSION_ID].to_numpy(), replicates, seed))
        if column != FI.COL_GO_REMOVED_VIDEO:
            gap = np.abs(go - df[FI.COL_GO_REMOVED_VIDEO].to_numpy(float))
            _put(stats, FI.SUMMARY_GAP, _mean_and_interval(gap, sessions, replicates, seed))
            _put(stats, FI.SUMMARY_DELTA_CORR, _delta_correlation(df, column, replicates, seed))
            both = picks.merge(reference, on=FRAME_KEYS, suffixes=("", "_reference"))
            # only frames where both interventions cover the same objects compare argmaxes fairly
            same = (both[FI.COL_INSTANCE_ID] == both[f"{FI.COL_INSTANCE_ID}_reference"]).to_numpy(float)
            _put(stats, FI.SUMMARY_SAME_ARGMAX, _mean_and_interval(same, both[FI.COL_SESSION_ID].to_numpy(),
                                                                  replicates, seed))
        out[FI.SUMMARY_INTERVENTIONS][name] = stats
    return out


SUMMARY_STATISTICS = (FI.SUMMARY_MEAN_GO, FI.SUMMARY_GO_WHEN_CAUSE, FI.SUMMARY_GO_WHEN_NOT_CAUSE, FI.SUMMARY_PICKS_RISK,
                      FI.SUMMARY_GAP, FI.SUMMARY_DELTA_CORR, FI.SUMMARY_SAME_ARGMAX)


def fidelity_rows(summary: dict) -> pd.DataFrame:
    """The intervention-fidelity table: a row per intervention, its pairs and each statistic as
    "value [lo, hi]" (an em dash where it has none, e.g. the removed video's gap to itself)."""
    def cell(stats, key):
        v = stats.get(key)
        if v is None:
            return "—"
        lo, hi = stats.get(key + FI.SUMMARY_LO), stats.get(key + FI.SUMMARY_HI)
        return f"{v:.3f}" + (f" [{lo:.3f}, {hi:.3f}]" if lo is not None and hi is not None else "")

    rows = [{FI.COL_INTERVENTION: name, FI.SUMMARY_PAIRS: int(stats[FI.SUMMARY_PAIRS]),
             **{key: cell(stats, key) for key in SUMMARY_STATISTICS}}
            for name, stats in summary[FI.SUMMARY_INTERVENTIONS].items()]
    return pd.DataFrame(rows, columns=[FI.COL_INTERVENTION, FI.SUMMARY_PAIRS, *SUMMARY_STATISTICS])


def fidelity_caption(summary: dict) -> str:
    return (f"intervention fidelity: {summary[FI.SUMMARY_FRAMES]} Test2 frames, baseline predicts Stop on "
            f"{summary[FI.SUMMARY_BASELINE_STOP]}")


def format_fidelity(summary: dict) -> str:
    """The intervention-fidelity table as text (one row per intervention)."""
    rows = fidelity_rows(summary)
    lines = [fidelity_caption(summary), " | ".join(rows.columns)]
    lines += [" | ".join(str(v) for v in row) for row in rows.itertuples(index=False)]
    return "\n".join(lines)
