"""Scenario logic without rendering: intention-dependent causality and counterfactual rates."""
from __future__ import annotations

import numpy as np
import pytest

from schemas import hdd_layout as HL
from stages.synth import SynthParams, session_infos
from stages.synth import counterfactual as CF
from stages.synth import events as EVT
from stages.synth import scenarios as SCN

PARAMS = SynthParams(sessions=24, seed=0, duration=40.0)


@pytest.fixture(scope="module")
def plans():
    out = []
    for info in session_infos(PARAMS)[:10]:
        out.append(SCN.build_session(seed=info.seed, session_index=info.index, duration=41.0,
                                    world_seed=info.seed % 100000))
    return out


def _events(plan):
    return EVT.stimulus_events(plan.trace, {a.iid: a.cls for a in plan.agents})


def _on_left_crosswalk(plan, leg, agent):
    """Is this pedestrian on the crosswalk of the arm to the ego's left at this leg?"""
    from stages.synth.paths import LEFT_OF

    cwc, _ = SCN._arm_crosswalk(leg, LEFT_OF[leg.heading])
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
                factual = EVT.responding_at(evs, plan.n_steps)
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


@pytest.fixture(scope="module")
def v2_plans():
    params = SynthParams(sessions=24, seed=0, duration=20.0)
    out = []
    for info in session_infos(params)[:12]:
        kw = dict(seed=info.seed, session_index=info.index, duration=21.0, world_seed=info.seed % 100000)
        out.append((SCN.build_session(**kw), SCN.build_session(**kw, recipe="v2")))
    return out


def _in_view_distances(plan, k):
    """iid -> distance (m) of the agents ahead within +-40 degrees of the ego's heading at step k."""
    ego = np.array([plan.trace.x[k], plan.trace.y[k]])
    yaw = plan.trace.yaw[k]
    out = {}
    for a in plan.agents:
        st = a.states()
        if st["present"][k]:
            d = st["xy"][k] - ego
            fwd, left = d @ [np.cos(yaw), np.sin(yaw)], d @ [-np.sin(yaw), np.cos(yaw)]
            if fwd > 1 and abs(np.degrees(np.arctan2(left, fwd))) < 40:
                out[a.iid] = float(np.hypot(*d))
    return out


def test_v2_adds_bystanders_nearer_than_the_cause_that_never_make_the_ego_brake(v2_plans):
    placed = nearer = stops = 0
    nearest_is_cause = {"v1": 0, "v2": 0}
    for v1, v2 in v2_plans:
        assert np.array_equal(v1.trace.s, v2.trace.s) and np.array_equal(v1.trace.v, v2.trace.v)  # same drive
        bystanders = {a.iid for a in v2.agents if a.role == "bystander"}
        assert not {a.iid for a in v1.agents if a.role == "bystander"}
        assert not bystanders & set(v2.trace.agent.tolist())        # never the binding constraint
        placed += len(bystanders)
        for e1, e2 in zip(_events(v1), _events(v2), strict=True):   # the same events, the same causes
            assert (e1.k0, e1.k1, e1.risk.tolist()) == (e2.k0, e2.k1, e2.risk.tolist())
            if e1.response != "stop" or e1.risk[0] < 0:
                continue
            seen1, seen2 = _in_view_distances(v1, e1.k0), _in_view_distances(v2, e2.k0)
            if int(e1.risk[0]) not in seen1:
                continue
            stops += 1
            near1, near2 = min(seen1, key=seen1.get), min(seen2, key=seen2.get)
            nearest_is_cause["v1"] += near1 == e1.risk[0]
            nearest_is_cause["v2"] += near2 == e2.risk[0]
            if near2 in bystanders:
                nearer += 1
                assert seen2[near2] < seen2[int(e2.risk[0])]
            else:
                assert near2 == near1
    assert stops >= 6 and placed >= 4 and nearer >= 3, (stops, placed, nearer)
    assert nearest_is_cause["v2"] < nearest_is_cause["v1"], nearest_is_cause


def test_recipe_is_checked_and_v1_releases_keep_their_hash():
    from stages.sources.synth import Params, release_hash

    with pytest.raises(ValueError, match="recipe"):
        SynthParams(recipe="v3")
    with pytest.raises(ValueError, match="recipe"):
        SCN.build_session(seed=0, session_index=0, duration=5.0, world_seed=0, recipe="v3")
    v1, v2 = Params(sessions=4), Params(sessions=4, recipe="v2")
    # the v1 hash is the one of releases written before the recipe field existed (data_catalog demo)
    assert release_hash(v1) == release_hash(Params(sessions=4, recipe="v1")) != release_hash(v2)
    # the demo catalog's release, hashed by the code before recipes existed (commit a21beaa)
    demo = Params(sessions=28, seed=0, size=(640, 360), fps=10, duration=20, test_fraction=0.25, val_fraction=0.1)
    assert release_hash(demo) == "28e13c22585baee6"
