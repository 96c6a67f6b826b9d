"""Hand-made windows and risk_scores rows for the evaluate and report tests.

Rows carry every column the evaluation reads; ranks are written out from the
given scores here (candidates first, then by descending score), so a test
states its inputs, not the code under test.
"""
from __future__ import annotations

import numpy as np

from schemas import labels as LB
from schemas import scores as SC


def window_row(clip, end_frame, cause, box, *, split=LB.SPLIT_TEST1, test2=True, response=1, event=None,
               session="s", response_next=None, speed=np.nan, accel=np.nan, mid=None, dense=None):
    return {LB.COL_SESSION: session, LB.COL_CLIP_ID: clip, LB.COL_WINDOW_END_IDX: end_frame // 10,
            LB.COL_WINDOW_END_FRAME: end_frame, LB.COL_TIMESTAMP_MS: end_frame * 33, LB.COL_INTENTION: 1,
            LB.COL_RESPONSE: response, LB.COL_CAUSE: cause, LB.COL_SPLIT: split, LB.COL_TEST2: test2,
            **dict(zip(LB.RISK_BOX, box)), LB.COL_RISK_TRACK_ID: -1,
            LB.COL_EVENT_ID: event if event is not None else end_frame,
            LB.COL_TEST2_MID: test2 if mid is None else mid, LB.COL_TEST2_DENSE: test2 if dense is None else dense,
            LB.COL_RESPONSE_NEXT: response if response_next is None else response_next,
            LB.COL_EGO_SPEED: speed, LB.COL_EGO_ACCEL: accel}


def risk_rows(clip, end_frame, tracks, go_removed, attention, go_baseline=0.2, candidate=None, split=LB.SPLIT_TEST1,
              go_placebo=None, distance=None):
    """tracks: {track_id: box}.  causation and causation_placebo rank by go_removed, both
    correlations by attention, every other method by track order (first = best)."""
    tids = list(tracks)
    n = len(tids)
    cand = np.ones(n, bool) if candidate is None else np.asarray(candidate, bool)
    placebo = np.full(n, np.nan) if go_placebo is None else np.asarray(go_placebo, float)
    dist = np.full(n, np.nan) if distance is None else np.asarray(distance, float)
    by_order = list(range(n, 0, -1))
    scores = {SC.METHOD_CAUSATION: go_removed, SC.METHOD_CAUSATION_PLACEBO: go_removed,
              SC.METHOD_CORRELATION: attention, SC.METHOD_CORRELATION_MEAN: attention}
    rows = []
    for method in SC.METHODS:
        value = np.asarray(scores.get(method, by_order), float)
        order = sorted(range(n), key=lambda k: (not cand[k], -value[k], tids[k]))
        rank = {k: r + 1 for r, k in enumerate(order)}
        for k, tid in enumerate(tids):
            rows.append({SC.COL_SESSION: "s", SC.COL_CLIP_ID: clip, SC.COL_WINDOW_END_FRAME: end_frame,
                         SC.COL_TIMESTAMP_MS: end_frame * 33, SC.COL_TRACK_ID: tid, SC.COL_CLASS: "car", **dict(zip(SC.BOX, tracks[tid])), SC.COL_GO_BASELINE: go_baseline,
                         SC.COL_GO_REMOVED: go_removed[k], SC.COL_RISK_SCORE: float(value[k]),
                         SC.COL_DELTA: go_removed[k] - go_baseline, SC.COL_RANK: rank[k], SC.COL_METHOD: method,
                         SC.COL_TEST2: True, SC.COL_WINDOW_END_IDX: end_frame // 10, SC.COL_SPLIT: split,
                         SC.COL_CANDIDATE: bool(cand[k]), SC.COL_GO_PLACEBO: placebo[k],
                         SC.COL_PLACEBO_CLEAR: bool(np.isfinite(placebo[k])), SC.COL_DISTANCE: dist[k],
                         SC.COL_ATTENTION: attention[k], SC.COL_ATTENTION_LAST: attention[k]})
    return rows


def prediction_rows(keys_p_go, split=LB.SPLIT_TEST1, response=1):
    """[(clip, end_frame, p_go)] -> PREDICTIONS rows."""
    return [{SC.COL_SESSION: "s", SC.COL_CLIP_ID: c, SC.COL_WINDOW_END_FRAME: f, SC.COL_WINDOW_END_IDX: f // 10,
             SC.COL_SPLIT: split, SC.COL_RESPONSE: response, SC.COL_INTENTION: 1, SC.COL_P_GO: p,
             SC.COL_P_STOP: 1 - p, SC.COL_INTENTION_PROB: [0.5, 0.5]} for c, f, p in keys_p_go]
