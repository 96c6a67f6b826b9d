"""Counterfactual ground truth: re-simulate the ego without one object.

Design note
-----------
For each Stop / Deviate event, frames are sampled at CF_SAMPLE_FPS; every
agent visible in a sampled frame is removed in turn and the ego alone is
re-simulated (other agents' trajectories are fixed plans that never react to
the ego, so removing k changes nothing else).  The re-simulation starts
CF_LEAD_S before the event from the factual ego state (and stop-sign waiting
state) and runs a little past the event; no rendering is involved.
``ego_stops_without`` = the re-simulated ego is in a Stop or Deviate event
within CF_TOLERANCE_S of the frame AND is still within CF_SAME_PLACE_M of where
the factual ego was (a stop 50 m further on, at a red light the ego would only
have reached without the lead car, is a different stop, not this one);
``causal`` = not that.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from schemas import synth as SY
from stages.synth import events as EVT
from stages.synth import planner as PL
from stages.synth.agents import DT

CF_LEAD_S = 8.0
CF_TAIL_S = 3.0


def empty_table() -> pd.DataFrame:
    df = pd.DataFrame({c: [] for c in SY.COUNTERFACTUAL_COLUMNS})
    return _types(df)


def _types(df: pd.DataFrame) -> pd.DataFrame:
    t = {SY.COL_EVENT_ID: np.int32, SY.COL_FRAME: np.int64, SY.COL_TIMESTAMP_MS: np.int64,
         SY.COL_INSTANCE_ID: np.int64, **{c: np.float32 for c in (*SY.BOX, SY.COL_VISIBLE_FRACTION)},
         SY.COL_IS_RISK: bool, SY.COL_EGO_STOPS_WITHOUT: bool, SY.COL_CAUSAL: bool}
    df = df.astype(t)
    df[SY.COL_RESPONSE] = df[SY.COL_RESPONSE].astype(str)
    df[SY.COL_CLASS] = df[SY.COL_CLASS].astype(str)
    return df[list(SY.COUNTERFACTUAL_COLUMNS)]


def sample_frames(ego: pd.DataFrame, k0: int, k1: int, fps: float) -> list[int]:
    """Video frames inside steps [k0, k1], one per 1/CF_SAMPLE_FPS seconds."""
    t = ego[SY.COL_TIMESTAMP_MS].to_numpy() / 1000.0
    inside = np.nonzero((t >= k0 * DT - 1e-9) & (t <= k1 * DT + 1e-9))[0]
    out, last_bin = [], None
    for f in inside:
        b = int(np.floor(t[f] * SY.CF_SAMPLE_FPS + 1e-6))
        if b != last_bin:
            out.append(int(f))
            last_bin = b
    return out


def resimulate(plan, removed: int, k0: int, k1: int) -> tuple[PL.EgoTrace, np.ndarray]:
    """Ego trace without agent ``removed`` over steps [k0, k1) and its responding mask."""
    ag = PL.AgentArrays.build(plan.agents, plan.n_steps)
    tr = plan.trace
    cf = PL.simulate(plan.route, ag, plan.world, plan.n_steps, removed=frozenset({removed}), k0=k0,
                     s_init=float(tr.s[k0]), v_init=float(tr.v[k0]), k1=k1,
                     sign_state=PL.sign_state_at(plan.route, tr, k0))
    cf = PL.merge(tr, cf, k0)
    # steps after k1 were not simulated: mark them unbound so no event leaks from the factual run
    cf.kind[k1:] = 0
    cf.offset[k1:] = 0.0
    cls_of = {a.iid: a.cls for a in plan.agents}
    evs = EVT.stimulus_events(cf, cls_of)
    return cf, EVT.responding_at(evs, len(cf.v))


def stops_without(plan, cf: PL.EgoTrace, responding: np.ndarray, k: int) -> bool:
    """Does the counterfactual ego still stop/deviate here (see module docstring)?"""
    tol = int(round(SY.CF_TOLERANCE_S / DT))
    n = len(responding)
    lo, hi = max(k - tol, 0), min(k + tol + 1, n)
    idx = np.nonzero(responding[lo:hi])[0] + lo
    if not len(idx):
        return False
    return bool((np.abs(cf.s[idx] - plan.trace.s[k]) < SY.CF_SAME_PLACE_M).any())


def counterfactual_table(plan, stim: list, ego: pd.DataFrame, boxes_at, fps: float) -> pd.DataFrame:
    rows = []
    n = plan.n_steps
    ms = ego[SY.COL_TIMESTAMP_MS].to_numpy()
    for ei, e in enumerate(stim):
        frames = sample_frames(ego, e.k0, e.k1, fps)
        if not frames:
            continue
        per_frame = {f: boxes_at(f) for f in frames}
        objects = sorted({int(i) for b in per_frame.values() for i in b[SY.COL_INSTANCE_ID]})
        k0 = max(e.k0 - int(CF_LEAD_S / DT), 0)
        k1 = min(e.k1 + int(CF_TAIL_S / DT), n)
        cache = {}
        for iid in objects:
            cache[iid] = resimulate(plan, iid, k0, k1)
        for f in frames:
            k = int(round(ms[f] / 1000.0 / DT))
            q = min(max(k - e.k0, 0), len(e.risk) - 1)
            for r in per_frame[f].itertuples(index=False):
                cf, resp = cache[int(r.instance_id)]
                stops = stops_without(plan, cf, resp, k)
                rows.append((ei, e.response, int(f), int(ms[f]), int(r.instance_id), r._1, r.x1, r.y1, r.x2, r.y2,
                             r.visible_fraction, int(r.instance_id) == int(e.risk[q]), stops, not stops))
    if not rows:
        return empty_table()
    return _types(pd.DataFrame(rows, columns=list(SY.COUNTERFACTUAL_COLUMNS)))
