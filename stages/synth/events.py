"""Annotation layers from a simulated drive: goal (intention), stimulus (stop/deviate), cause.

Design note
-----------
The labels are read off the ego planner, not guessed from the video:

* Stop: a run of steps in which a constraint binds the ego (gaps under
  MERGE_GAP_S merged) and the ego gets below NEAR_STOP_MPS.  It starts where
  the braking that leads to the near-stop starts and ends once the ego is
  released or back above RESUME_MPS.
* Deviate: the ego's path is shifted around a parked vehicle.
* Cause, per step of a Stop: the binding constraint's kind (leader ->
  congestion, crossing person -> crossing pedestrian, crossing vehicle or
  cyclist -> crossing vehicle, light -> red light, stop line -> sign); the risk
  object is the binding agent.  Unbound steps inside a Stop take the nearest
  bound step's cause.
* Goal: route maneuvers (turns, intersection passing, lane changes, mid-block
  crosswalk passing) over fixed windows around the maneuver; background
  elsewhere (not written, as in HDD).

Everything here is a pure function of (route legs, trace, agent classes), so
the counterfactual uses the same code on a re-simulated trace.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.synth.agents import DT
from stages.synth.planner import EGO_LENGTH, KIND_CODES

NEAR_STOP_MPS = 1.5
RESUME_MPS = 3.0
MERGE_GAP_S = 1.0
MIN_EVENT_S = 0.5


@dataclass
class StimulusEvent:
    response: str            # stop / deviate
    k0: int                  # first step (inclusive)
    k1: int                  # last step (inclusive)
    cause: np.ndarray        # (k1-k0+1,) cause name per step
    risk: np.ndarray         # (k1-k0+1,) risk agent iid per step, -1 if none


def _runs(mask: np.ndarray, merge_gap: int = 0) -> list[tuple[int, int]]:
    idx = np.nonzero(mask)[0]
    if not len(idx):
        return []
    runs = [[idx[0], idx[0]]]
    for k in idx[1:]:
        if k - runs[-1][1] <= merge_gap + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    return [(int(a), int(b)) for a, b in runs]


def _cause_of(kind: int, agent: int, cls_of: dict) -> str:
    name = KIND_CODES[kind]
    if name == "lead":
        return "congestion"
    if name == "crossing":
        return "crossing pedestrian" if cls_of.get(agent) == "person" else "crossing vehicle"
    if name == "light":
        return "red light"
    if name == "sign":
        return "sign"
    return "none"


def stimulus_events(trace, cls_of: dict) -> list[StimulusEvent]:
    """Stop and Deviate events of a trace (cls_of: agent iid -> class name)."""
    n = len(trace.v)
    bound = trace.kind > 0
    events = []
    for a, b in _runs(bound, int(MERGE_GAP_S / DT)):
        slow = np.nonzero(trace.v[a:b + 1] < NEAR_STOP_MPS)[0]
        if not len(slow):
            continue
        first, last = a + slow[0], a + slow[-1]
        k0 = first
        while k0 > a and trace.a[k0 - 1] < -0.5:
            k0 -= 1
        k1 = last
        while k1 < b and trace.v[k1 + 1] < RESUME_MPS:
            k1 += 1
        if (k1 - k0 + 1) * DT < MIN_EVENT_S:
            continue
        causes = np.array([_cause_of(int(trace.kind[k]), int(trace.agent[k]), cls_of) for k in range(k0, k1 + 1)],
                          dtype=object)
        risk = np.where(trace.kind[k0:k1 + 1] > 0, trace.agent[k0:k1 + 1], -1).astype(np.int64)
        # unbound steps: nearest bound step's cause and risk object
        bidx = np.nonzero(causes != "none")[0]
        if not len(bidx):
            continue
        for q in np.nonzero(causes == "none")[0]:
            src = bidx[np.argmin(np.abs(bidx - q))]
            causes[q], risk[q] = causes[src], risk[src]
        events.append(StimulusEvent("stop", int(k0), int(k1), causes, risk))
    # deviations
    dev = np.abs(trace.offset) > 0.15
    for a, b in _runs(dev, int(MERGE_GAP_S / DT)):
        if (b - a + 1) * DT < MIN_EVENT_S:
            continue
        risk = np.full(b - a + 1, -1, np.int64)
        for iid, (s0, s1) in trace.deviations.items():
            inside = (trace.s[a:b + 1] >= s0) & (trace.s[a:b + 1] <= s1)
            risk[inside] = iid
        # ramps can lie outside a bump's core: nearest labelled step
        lab = np.nonzero(risk >= 0)[0]
        if not len(lab):
            continue
        for q in np.nonzero(risk < 0)[0]:
            risk[q] = risk[lab[np.argmin(np.abs(lab - q))]]
        events.append(StimulusEvent("deviate", a, b, np.array(["parked vehicle"] * (b - a + 1), dtype=object),
                                    risk))
    events.sort(key=lambda e: e.k0)
    return events


def responding_at(events: list[StimulusEvent], n: int) -> np.ndarray:
    """(n,) bool: the ego is in a Stop or Deviate event at that step."""
    out = np.zeros(n, bool)
    for e in events:
        out[e.k0:e.k1 + 1] = True
    return out


def goal_events(legs, trace) -> list[tuple[str, float, float]]:
    """(intention name, t0 s, t1 s) from the route legs and the ego's timing."""
    s = trace.s
    t = np.arange(len(s)) * DT
    smax = s.max()

    def time_of(x):
        idx = np.nonzero(s >= x)[0]
        return float(t[idx[0]]) if len(idx) else None

    out = []

    def add(name, s0, s1):
        if s0 > smax:
            return
        t0 = time_of(s0)
        t1 = time_of(min(s1, smax)) if s1 <= smax else float(t[-1])
        if t0 is None or t1 is None or t1 - t0 < 0.5:
            return
        out.append((name, t0, t1))

    for leg in legs:
        if leg.s_cw is not None and leg.midblock == "crosswalk_ped":
            add("crosswalk passing", leg.s_cw - 30.0, leg.s_cw + 4.0)
        for ch in [leg.lane_change] + list(getattr(leg, "extra_changes", [])):
            if ch is not None:
                s0, s1, side = ch
                add(f"{side} lane change", s0 - 3.0, s1 + 2.0)
        front = EGO_LENGTH / 2
        if leg.maneuver == "L":
            add("left turn", leg.s_line - 18.0 - front, leg.s_exit)
        elif leg.maneuver == "R":
            add("right turn", leg.s_line - 15.0 - front, leg.s_exit)
        else:
            add("intersection passing", leg.s_line - 15.0 - front, leg.s_exit + 2.0)
    out.sort(key=lambda e: e[1])
    # one intention at a time: an event ends where the next one starts
    clipped = []
    for q, (name, t0, t1) in enumerate(out):
        if q + 1 < len(out):
            t1 = min(t1, out[q + 1][1])
        if t1 - t0 >= 0.5:
            clipped.append((name, t0, t1))
    return clipped
