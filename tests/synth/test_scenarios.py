"""Scenario logic without rendering: intention-dependent causality and counterfactual rates."""
from __future__ import annotations

import numpy as np
import pytest

from schemas import hdd_layout as HL
from stages.synth import SynthParams, session_infos
from stages.synth import counterfactual as CF
from stages.synth import events as EV
from stages.synth import scenarios as SC

PARAMS = SynthParams(sessions=24, seed=0, duration=40.0)


@pytest.fixture(scope="module")
def plans():
    out = []
    for info in session_infos(PARAMS)[:10]:
        out.append(SC.build_session(seed=info.seed, session_index=info.index, duration=41.0,
                                    world_seed=info.seed % 100000))
    return out


def _events(plan):
    return EV.stimulus_events(plan.trace, {a.iid: a.cls for a in plan.agents})


def _on_left_crosswalk(plan, leg, agent):
    """Is this pedestrian on the crosswalk of the arm to the ego's left at this leg?"""
    from stages.synth.paths import LEFT_OF

    cwc, _ = SC._arm_crosswalk(leg, LEFT_OF[leg.heading])
    return np.hypot(*(agent.path.pts.mean(0) - cwc)) < 3.0


@pytest.mark.slow
def test_left_crosswalk_pedestrian_matters_only_when_turning_left(plans):
    seen = {"L": 0, "R": 0}
    for plan in plans:
        evs = _events(plan)
        risk_ids = {int(r) for e in evs for r in e.risk}
        for leg in plan.legs:
            if leg.element != "turn_ped" or leg.s_line > plan.trace.s.max():
                continue
            peds = [a for a in plan.agents if a.cls == "person" and a.kind == "pedestrian" and
                    _on_left_crosswalk(plan, leg, a)]
            for p in peds:
                cf, k_cf = CF.resimulate(plan, p.iid, 0, plan.n_steps)
                factual = EV.responding_at(evs, plan.n_steps)
                if leg.maneuver == "L":
                    # labelled risk object, and without it the ego does not stop there
                    assert p.iid in risk_ids
                    k = [e for e in evs if p.iid in set(e.risk.tolist())][0]
                    mid = k.k0 + int(np.nonzero(k.risk == p.iid)[0].mean())
                    assert factual[mid] and not CF.stops_without(plan, cf, k_cf, mid)
                    seen["L"] += 1
                else:
                    assert p.iid not in risk_ids
                    assert (k_cf == factual).mean() > 0.99
                    seen["R"] += 1
    assert seen["L"] >= 1 and seen["R"] >= 1, seen


@pytest.mark.slow
def test_counterfactual_rates_on_test2_events(plans):
    risk_removed, risk_total = 0, 0
    other_changed, other_total = 0, 0
    for plan in plans:
        evs = _events(plan)
        n = plan.n_steps
        for e in evs:
            causes = set(e.cause.tolist())
            if not causes & set(HL.TEST2_CAUSES):
                continue
            mid = (e.k0 + e.k1) // 2
            rid = int(e.risk[mid - e.k0])
            if rid < 0:
                continue
            k0, k1 = max(e.k0 - 80, 0), min(e.k1 + 30, n)
            cf, resp = CF.resimulate(plan, rid, k0, k1)
            risk_total += 1
            risk_removed += int(not CF.stops_without(plan, cf, resp, mid))
            # every other agent present near the ego at that step
            ex, ey = plan.trace.x[mid], plan.trace.y[mid]
            for a in plan.agents:
                st = a.states()
                if a.iid == rid or not st["present"][mid]:
                    continue
                if np.hypot(*(st["xy"][mid] - (ex, ey))) > 40:
                    continue
                cf2, r2 = CF.resimulate(plan, a.iid, k0, k1)
                other_total += 1
                other_changed += int(not CF.stops_without(plan, cf2, r2, mid))
    assert risk_total >= 8 and other_total >= 20
    assert risk_removed / risk_total >= 0.9, (risk_removed, risk_total)
    assert other_changed / other_total <= 0.05, (other_changed, other_total)


def test_every_stop_scene_has_non_causal_objects(plans):
    for plan in plans:
        for e in _events(plan):
            mid = (e.k0 + e.k1) // 2
            ex, ey = plan.trace.x[mid], plan.trace.y[mid]
            near = [a for a in plan.agents if a.states()["present"][mid] and a.iid not in set(e.risk.tolist())
                    and np.hypot(*(a.states()["xy"][mid] - (ex, ey))) < 60]
            assert near, (e.response, e.cause[0])
