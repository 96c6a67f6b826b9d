"""Session builder: ego route with intentions, scenario elements and their agents.

Design note
-----------
A session is a drive through the grid: a sequence of blocks, each ending at an
intersection where the ego goes straight, turns left or turns right (the
intention).  Each block may carry a mid-block element (congestion, a parked
vehicle partly blocking the lane, a pedestrian on a mid-block crosswalk) and
each intersection an element (red light, stop sign, crossing vehicle, oncoming
vehicle during a left turn, pedestrian on the crosswalk of the arm the ego
turns into, plain passing).  Elements are drawn from rotating cycles offset by
the session index, so every split sees every scenario.

Agents of an element are timed against the ego: the builder simulates the ego
with the agents placed so far, reads when it reaches the element, and plans
the new agents to meet it there (e.g. a pedestrian reaches the ego lane just
before the ego).  Every block also gets distractors that never bind: oncoming
and receding traffic, sidewalk pedestrians, parked cars out of the path,
pedestrians on the crosswalk the ego does NOT turn into, cross traffic that
has passed or waits at its own red light.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.synth import agents as AG
from stages.synth import planner as PL
from stages.synth import world as W
from stages.synth.agents import DT, Agent
from stages.synth.paths import (LEFT_OF, OPPOSITE, RIGHT_OF, Path, fwd_vec, lane_change_points, lane_offset,
                                lane_point, right_vec, turn_points)

MIDBLOCK_CYCLE = ("congestion", "parked", "parked", "congestion", "parked", "congestion", "none")
INTERSECTION_CYCLE = ("turn_ped", "cross_vehicle", "red_light", "left_yield", "turn_ped", "stop_sign",
                      "cross_vehicle", "green_pass", "left_yield")


@dataclass
class Leg:
    """One block + intersection of the route (arc lengths on the ego path)."""

    i: int
    j: int
    heading: str         # approach heading
    maneuver: str        # S / L / R
    h_out: str
    s_block: float       # block start (exit of the previous intersection)
    s_line: float        # stop line
    s_exit: float        # end of the turn / crossing
    lane_in: int         # lane at the stop line
    lane_out: int
    lane_start: int = 1  # lane at the block start (before any lane change)
    midblock: str = "none"
    element: str = "green_pass"
    s_cw: float | None = None          # mid-block crosswalk
    lane_change: tuple | None = None   # (s_from, s_to, 'left'/'right')
    control: str = W.UNCONTROLLED
    extra_changes: list = field(default_factory=list)  # further lane changes in the block


@dataclass
class SessionPlan:
    route: PL.Route
    legs: list
    agents: list
    world: W.WorldSpec
    n_steps: int
    lighting: str
    trace: PL.EgoTrace = None
    goal_events: list = field(default_factory=list)  # (name, t0, t1)


def build_route(rng: np.random.Generator, session_index: int, length_needed: float):
    """Ego path and legs.  Scenario choice cycles with the session index."""
    h, i, j, lane = "N", 0, 0, 1
    start_along = -150.0
    pts = [lane_point(i, j, h, lane, start_along)]
    s_acc = 0.0
    legs = []
    extra_changes = []
    visited = set()
    k = 0
    mb_off = session_index
    el_off = session_index * 2

    def add(new_pts):
        nonlocal s_acc
        new_pts = np.asarray(new_pts, float)
        allp = np.concatenate([[pts[-1]], new_pts])
        s_acc += float(np.hypot(*np.diff(allp, axis=0).T).sum())
        pts.extend(list(new_pts))

    while s_acc < length_needed:
        element = INTERSECTION_CYCLE[(el_off + k) % len(INTERSECTION_CYCLE)]
        midblock = MIDBLOCK_CYCLE[(mb_off + k) % len(MIDBLOCK_CYCLE)]
        # mid-block crosswalk on this block?  (only N-S roads, see world.has_midblock_crosswalk)
        jb = j - 1 if h == "N" else j
        cw = h in ("N", "S") and W.has_midblock_crosswalk(i, jb)
        if cw and rng.random() < 0.8:
            midblock = "crosswalk_ped"
        # maneuver
        if element in ("left_yield",):
            man = "L"
        elif element == "turn_ped":
            man = "L" if rng.random() < 0.5 else "R"
        elif element == "cross_vehicle":
            man = "S"
        else:
            man = ("S", "L", "R")[int(rng.integers(3))]
        for _ in range(3):  # do not revisit an intersection
            h_out = {"S": h, "L": LEFT_OF[h], "R": RIGHT_OF[h]}[man]
            ni, nj = i + int(fwd_vec(h_out)[0]), j + int(fwd_vec(h_out)[1])
            if (ni, nj) not in visited:
                break
            man = "S" if man != "S" else "R"
        h_out = {"S": h, "L": LEFT_OF[h], "R": RIGHT_OF[h]}[man]
        lane_need = {"L": 0, "R": 1}.get(man, lane if rng.random() < 0.6 else 1 - lane)
        s_block = s_acc  # pts[-1] is the block start
        block_start_along = start_along if k == 0 else W.STOP_LINE
        early_change = None
        if midblock == "parked" and lane != 1:
            # the parked vehicle is at the right curb: move to the right lane first
            p_lc = lane_point(i, j, h, lane, -W.BLOCK + W.STOP_LINE + 6.0)
            add([p_lc])
            s_lc0 = s_acc
            seg = lane_change_points(p_lc, h, lane_offset(1) - lane_offset(lane), 20.0)[1:]
            add(seg)
            early_change = (s_lc0, s_acc, "right")
            lane = 1
        lane_change = None
        # straight to the lane-change point (block-local along from intersection (i, j))
        lc_at = -36.0
        lane_start = lane
        if lane_need != lane:
            p_lc = lane_point(i, j, h, lane, lc_at)  # along relative to (i, j)
            add([p_lc])
            s_lc0 = s_acc
            dlat = lane_offset(lane_need) - lane_offset(lane)
            seg = lane_change_points(p_lc, h, dlat, 20.0)[1:]
            add(seg)
            lane_change = (s_lc0, s_acc, "right" if dlat > 0 else "left")
            lane = lane_need
        add([lane_point(i, j, h, lane, -W.STOP_LINE)])
        s_line = s_acc
        lane_out = lane if man == "S" else (0 if man == "L" else 1)
        add(turn_points(i, j, h, lane, h_out, lane_out)[1:])
        s_exit = s_acc
        s_cw = None
        if cw:
            s_cw = s_block + (W.MIDBLOCK_CW - block_start_along) if k > 0 else None
        if early_change is not None:
            lane_change = early_change if lane_change is None else lane_change
            extra_changes.append(early_change)
        control = {"red_light": W.SIGNAL, "green_pass": W.SIGNAL, "left_yield": W.SIGNAL,
                   "turn_ped": W.SIGNAL if rng.random() < 0.6 else W.UNCONTROLLED,
                   "stop_sign": W.STOP, "cross_vehicle": W.UNCONTROLLED}[element]
        legs.append(Leg(i=i, j=j, heading=h, maneuver=man, h_out=h_out, s_block=s_block, s_line=s_line,
                        s_exit=s_exit, lane_in=lane, lane_out=lane_out, midblock=midblock, element=element,
                        s_cw=s_cw, lane_change=lane_change, control=control, lane_start=lane_start))
        visited.add((i, j))
        h, lane = h_out, lane_out
        i, j = i + int(fwd_vec(h)[0]), j + int(fwd_vec(h)[1])
        k += 1  # the next block starts at this exit point (along = +STOP_LINE)
    add([lane_point(i, j, h, lane, -W.STOP_LINE)])
    for leg in legs:
        leg.extra_changes = [c for c in extra_changes if leg.s_block <= c[0] < leg.s_line and c != leg.lane_change]
    return Path.from_points(np.array(pts)), legs


class Builder:
    """Places agents for a session (see module docstring)."""

    def __init__(self, seed: int, session_index: int, duration: float):
        self.rng = np.random.default_rng(seed)
        self.n = int(round(duration / DT)) + 1
        self.duration = duration
        self.session_index = session_index
        self.agents: list[Agent] = []
        self.next_id = 1

    # ----------------------------------------------------------------- helpers
    def appearance(self, cls: str) -> dict:
        look = {"person": AG.make_person, "bicycle": AG.make_cyclist}
        return look[cls](self.rng) if cls in look else AG.make_vehicle(self.rng, cls)

    def add(self, cls: str, kind: str, path: Path, s: np.ndarray, role: str = "", app: dict | None = None) -> Agent:
        if np.all(np.isnan(s)):
            return None
        app = self.appearance(cls) if app is None else app
        a = Agent(iid=self.next_id, cls=cls, kind=kind, path=path, s=s, role=role, **app)
        self.next_id += 1
        self.agents.append(a)
        return a

    def vehicle_cls(self, p_big: float = 0.2) -> str:
        r = self.rng.random()
        return "car" if r > p_big else ("truck" if r > p_big / 2 else "bus")

    def lane_path(self, i, j, h, lane, a0, a1) -> Path:
        return Path.from_points(np.stack([lane_point(i, j, h, lane, a0), lane_point(i, j, h, lane, a1)]))

    def timed_on_path(self, path: Path, s_meet: float, t_meet: float, v: float, t_pre: float = 30.0):
        """Constant speed v along path, at arc s_meet at time t_meet."""
        s0 = s_meet - v * t_meet
        s = s0 + v * np.arange(self.n) * DT
        s[(s < 0) | (s > path.length)] = np.nan
        return s


def t_at(trace: PL.EgoTrace, s: float) -> float:
    """Time (s) at which the ego reaches arc length s (end of session if never)."""
    idx = np.nonzero(trace.s >= s)[0]
    valid = idx[idx > 0] if len(idx) else idx
    if not len(valid):
        return len(trace.s) * DT + 5.0
    return float(valid[0] * DT)


def light_offset_for(world: W.WorldSpec, approach: str, t: float, phase: float) -> float:
    """Cycle offset so that ``approach`` is at ``phase`` (s into its own cycle) at time t."""
    c = world.cycle_s
    ns = approach in ("N", "S")
    target = phase if ns else (phase + c / 2) % c
    return float((target - t) % c)


RECIPES = ("v1", "v2")
BYSTANDER_PROB = 0.85     # v2: chance that a leg whose stop has an object as its cause gets a bystander


def build_session(seed: int, session_index: int, duration: float, world_seed: int,
                  recipe: str = "v1") -> SessionPlan:
    """One session's plan.  Recipe "v1" is the HDD-like world (the cause of a stop is mostly
    the nearest object of its category); "v2" adds, on the legs whose stop has an
    object as its cause (mid-block or at the intersection), a pedestrian standing on the sidewalk nearer to the ego than that
    cause when the ego starts braking, who never makes the ego brake, so the nearest object
    is often not the cause.  v2 draws from its own random stream: its
    sessions are v1's plus these bystanders, and the ego drives exactly as in v1."""
    if recipe not in RECIPES:
        raise ValueError(f"SynthHDD recipe must be one of {RECIPES}, got {recipe!r}")
    b = Builder(seed, session_index, duration)
    bystander_rng = np.random.default_rng([seed, 2]) if recipe == "v2" else None
    rng = b.rng
    path, legs = build_route(rng, session_index, PL.V_DESIRED * duration + 60.0)
    n = b.n
    controls = []
    world_controls, offsets = [], []
    spec = W.WorldSpec(seed=world_seed)
    route = PL.Route(path=path, controls=controls)

    state = {"trace": None}

    def sim_all(spec_now, s_from=None):
        """Simulate the ego; with s_from, only from a little before the ego reaches s_from
        (what came before cannot depend on agents placed for later elements)."""
        ag = PL.AgentArrays.build(b.agents, n)
        old = state["trace"]
        if s_from is None or old is None:
            tr = PL.simulate(route, ag, spec_now, n, v_init=9.0)
        else:
            k0 = min(max(int(t_at(old, s_from) / DT) - 40, 0), n - 1)
            tr = PL.simulate(route, ag, spec_now, n, k0=k0, s_init=float(old.s[k0]), v_init=float(old.v[k0]),
                             sign_state=PL.sign_state_at(route, old, k0))
            tr = PL.merge(old, tr, k0)
        state["trace"] = tr
        return tr

    trace = sim_all(spec)
    for leg in legs:
        if leg.s_block > trace.s.max() + 5:
            break
        # ---------------- mid-block element
        if leg.midblock == "congestion":
            _congestion(b, path, leg, trace)
        elif leg.midblock == "parked":
            _parked(b, path, leg)
        elif leg.midblock == "crosswalk_ped":
            _crosswalk_ped(b, path, leg, trace)
        if leg.midblock != "none":
            trace = sim_all(spec, leg.s_block)
        _distractors(b, path, leg, trace)
        # ---------------- intersection element: timed against the ego arriving unhindered
        if leg.control == W.UNCONTROLLED or leg.element == "turn_ped":
            route.caps.append((leg.s_line - 12.0, leg.s_line + 14.0, 6.5))
        trace = sim_all(spec, leg.s_block)
        ta = t_at(trace, leg.s_line - PL.EGO_LENGTH / 2)
        world_controls.append((leg.i, leg.j, leg.control))
        if leg.control == W.SIGNAL:
            c = spec.cycle_s
            green = c / 2 - 4.0
            if leg.element == "red_light":
                off = light_offset_for(spec, leg.heading, ta - 3.0, c - 6.5)
            else:
                off = light_offset_for(spec, leg.heading, ta, 8.0)
            offsets.append((leg.i, leg.j, off))
        if leg.control != W.UNCONTROLLED:
            controls.append(PL.Control(leg.s_line, leg.control, leg.i, leg.j, leg.heading))
        spec = W.WorldSpec(seed=world_seed, controls=tuple(world_controls), light_offsets=tuple(offsets))
        trace = sim_all(spec, leg.s_block)
        el = leg.element
        if el == "turn_ped":
            _turn_ped(b, path, leg, trace)
        elif el == "cross_vehicle":
            _cross_vehicle(b, path, leg, trace)
        elif el == "left_yield":
            _left_yield(b, path, leg, trace)
        _cross_traffic_distractors(b, leg, trace, spec)
        trace = sim_all(spec, leg.s_block)
        if bystander_rng is not None and bystander_rng.random() < BYSTANDER_PROB:
            if _near_bystander(b, path, leg, trace, bystander_rng) is not None:
                after = sim_all(spec, leg.s_block)
                if np.allclose(after.s, trace.s, atol=0.05, equal_nan=True):
                    trace = after
                else:          # it would make the ego brake: a bystander must never be a cause
                    b.agents.pop()
                    b.next_id -= 1
                    trace = sim_all(spec, leg.s_block)
    state["trace"] = None
    final = sim_all(spec)
    lighting = ("sunny", "overcast", "dusk")[int(rng.integers(3))]
    plan = SessionPlan(route=route, legs=legs, agents=b.agents, world=spec, n_steps=n, lighting=lighting,
                       trace=final)
    return plan


# --------------------------------------------------------------------------- elements
def _ego_lane_path(path: Path, s0: float, s1: float, extend: float, heading_end: str) -> Path:
    """The ego path from s0 to s1, extended straight by ``extend`` metres."""
    ss = np.arange(s0, s1, 1.0)
    p = path.pos(ss)
    end = path.pos(s1)
    return Path.from_points(np.concatenate([p, [end, end + fwd_vec(heading_end) * extend]]))


def _congestion(b: Builder, path: Path, leg: Leg, trace):
    rng = b.rng
    s_in = max(leg.s_block + 3.0, 45.0)  # windows need ~7 s of history
    t0 = t_at(trace, s_in)
    k0 = min(int(t0 / DT), b.n - 1)
    v = float(max(trace.v[k0], 6.0))
    lp = _ego_lane_path(path, leg.s_block, leg.s_line, 150.0, leg.heading)
    gap0 = float(rng.uniform(14.0, 22.0))
    s0 = (trace.s[k0] - leg.s_block) + gap0 + PL.EGO_LENGTH
    t_brake = t0 + float(rng.uniform(0.8, 2.0))
    decel = float(rng.uniform(2.6, 3.6))
    hold = float(rng.uniform(1.5, 4.0))
    t_stop = t_brake + v / decel
    plan = [(0.0, v, 1.0), (t_brake, 0.0, decel), (t_stop + hold, 8.0, 1.5), (t_stop + hold + 6, 14.0, 1.0)]
    s = AG.schedule(b.n, t0, s0, v, plan, s_end=lp.length - 1)
    b.add(b.vehicle_cls(0.25), "lead", lp, s, role="risk")
    # adjacent lane: slows too, not in the ego lane (non-causal)
    other = 1 - leg.lane_start
    for off in (float(rng.uniform(-6, 4)), float(rng.uniform(12, 24))):
        if rng.random() < 0.3:
            continue
        ap = b.lane_path(leg.i, leg.j, leg.heading, other, -W.BLOCK + W.STOP_LINE, -W.STOP_LINE - 20)
        s_ego_local = trace.s[k0] - leg.s_block
        plan2 = [(0.0, v, 1.0), (t_brake + 0.5, float(rng.uniform(1.0, 3.0)), 2.0), (t_stop + hold, 10.0, 1.2)]
        s2 = AG.schedule(b.n, t0, s_ego_local + off + 4.0, v, plan2, s_end=ap.length - 1)
        b.add(b.vehicle_cls(0.2), "adjacent", ap, s2)


def _parked(b: Builder, path: Path, leg: Leg):
    rng = b.rng
    along = -W.BLOCK + W.STOP_LINE + float(rng.uniform(42.0, 52.0))
    cls = "car" if rng.random() < 0.8 else "truck"
    app = AG.make_vehicle(rng, cls)
    inner = float(rng.uniform(5.45, 6.3))   # edge nearest the median, offset from the road centre
    off = inner + app["width"] / 2  # not a column: Agent keyword arguments
    c = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK]) + fwd_vec(leg.heading) * along + right_vec(leg.heading) * off
    f = fwd_vec(leg.heading)
    pp = Path.from_points(np.stack([c - f * 0.5, c + f * 0.5]))
    s = np.full(b.n, 0.5)
    a = Agent(iid=b.next_id, cls=cls, kind="parked", path=pp, s=s, role="risk", **app)
    b.next_id += 1
    b.agents.append(a)
    # a second parked car further on, fully at the curb of the opposite side (non-causal)
    c2 = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK]) + f * (along + float(rng.uniform(-10, 25))) - \
        right_vec(leg.heading) * (W.ROAD_HW - 1.0)
    _parked_at(b, c2, OPPOSITE[leg.heading])


def _parked_at(b: Builder, c: np.ndarray, heading: str, cls: str = "car"):
    f = fwd_vec(heading)
    pp = Path.from_points(np.stack([c - f * 0.5, c + f * 0.5]))
    b.add(cls, "parked_out", pp, np.full(b.n, 0.5))


def _walk(b: Builder, p_from, p_to, t_start, speed, kind="pedestrian", role="", wait_before=None):
    """Pedestrian walking p_from -> p_to from t_start at speed; stands at p_from before."""
    pth = Path.from_points(np.stack([p_from, p_to]))
    t_on = t_start - (wait_before if wait_before is not None else 4.0)
    plan = [(0.0, 0.0, 5.0), (t_start, speed, 5.0)]
    s = AG.schedule(b.n, max(t_on, 0.0), 0.0, 0.0, plan, s_end=pth.length - 0.05)
    # stay a while at the far side instead of vanishing at once
    last = np.nonzero(~np.isnan(s))[0]
    if len(last):
        k = last[-1]
        s[k: min(k + 30, b.n)] = s[k]
    return b.add("person", kind, pth, s, role=role)


def _crosswalk_ped(b: Builder, path: Path, leg: Leg, trace):
    rng = b.rng
    if leg.s_cw is None:
        return
    h = leg.heading
    base = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK])
    along = -(W.BLOCK - W.MIDBLOCK_CW)  # the crosswalk is mid-block: 60 m before (i, j) either way
    cwc = base + fwd_vec(h) * along + fwd_vec(h) * float(rng.uniform(-0.8, 0.8))
    from_right = rng.random() < 0.55
    r = right_vec(h)
    side = 1.0 if from_right else -1.0
    p_from, p_to = cwc + r * side * 9.3, cwc - r * side * 9.3
    speed = float(rng.uniform(1.1, 1.6))
    # reach the near edge of the ego corridor just before the ego would
    lane_c = lane_offset(leg.lane_start)
    edge = lane_c + side * 1.8
    dist = abs(side * 9.3 - edge)
    t_ego = t_at(trace, leg.s_cw - PL.EGO_LENGTH / 2)
    t_start = t_ego + float(rng.uniform(-0.3, 0.8)) - dist / speed
    _walk(b, p_from, p_to, t_start, speed, role="risk")
    # a pedestrian waiting at the other end (non-causal)
    if rng.random() < 0.7:
        p = cwc - r * side * 9.8 + fwd_vec(h) * 1.0
        _walk(b, p, p + fwd_vec(h) * 0.01, 1e9, 0.0)


def _sidewalk_walkers(b: Builder, leg: Leg, t_mid: float, count: int):
    rng = b.rng
    for _ in range(count):
        side = 1.0 if rng.random() < 0.6 else -1.0
        along = -W.BLOCK + W.STOP_LINE + float(rng.uniform(10, 80))
        base = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK])
        lat = side * float(rng.uniform(W.ROAD_HW + 0.8, W.SIDEWALK_OUT - 0.6))
        d = fwd_vec(leg.heading) * (1 if rng.random() < 0.5 else -1)
        p0 = base + fwd_vec(leg.heading) * along + right_vec(leg.heading) * lat
        speed = float(rng.uniform(0.9, 1.6))
        t0 = t_mid - float(rng.uniform(2, 10))
        _walk(b, p0, p0 + d * 30.0, t0, speed, kind="sidewalk", wait_before=0.0)


def _distractors(b: Builder, path: Path, leg: Leg, trace):
    rng = b.rng
    t_mid = t_at(trace, leg.s_block + 40.0)
    _sidewalk_walkers(b, leg, t_mid, int(rng.integers(2, 5)))
    # oncoming traffic on the other side of the median (kept away from left turns)
    t_line = t_at(trace, leg.s_line)
    for _ in range(int(rng.integers(1, 4))):
        tm = t_mid + float(rng.uniform(-4, 6))
        if leg.maneuver == "L" and tm > t_line - 12:
            continue
        lane = int(rng.integers(2))
        h = OPPOSITE[leg.heading]
        # oncoming path: from beyond the intersection back along the block
        op = Path.from_points(np.stack([lane_point(leg.i, leg.j, h, lane, -W.STOP_LINE - 5.0),
                                        lane_point(leg.i, leg.j, h, lane, W.BLOCK)]))
        v = float(rng.uniform(8, 13))
        s = b.timed_on_path(op, op.length / 2, tm, v)
        b.add(b.vehicle_cls(0.2), "oncoming", op, s)
    # a cyclist riding at the curb of the oncoming side
    if rng.random() < 0.35:
        h = OPPOSITE[leg.heading]
        cp = Path.from_points(np.stack([lane_point(leg.i, leg.j, h, 1, -W.STOP_LINE - 5.0) + right_vec(h) * 1.2,
                                        lane_point(leg.i, leg.j, h, 1, W.BLOCK) + right_vec(h) * 1.2]))
        s = b.timed_on_path(cp, cp.length / 2, t_mid + float(rng.uniform(-3, 3)), float(rng.uniform(3.5, 5.5)))
        b.add("bicycle", "cyclist", cp, s)
    # receding / overtaking traffic in the other lane of the ego direction
    if rng.random() < 0.5 and leg.midblock not in ("parked",) and leg.lane_change is None:
        other = 1 - leg.lane_in
        rp = b.lane_path(leg.i, leg.j, leg.heading, other, -W.BLOCK + W.STOP_LINE + 5, -W.STOP_LINE - 25)
        v = float(rng.uniform(13.5, 16))
        t0 = t_at(trace, leg.s_block + 10.0)
        plan = [(0.0, v, 1.0)]
        s = AG.schedule(b.n, t0, float(rng.uniform(8, 16)), v, plan, s_end=rp.length - 1)
        b.add("car", "receding", rp, s)
    # parked car out of the path: at the curb of the lane the ego is not in, or opposite side
    if rng.random() < 0.6:
        along = -W.BLOCK + W.STOP_LINE + float(rng.uniform(20, 80))
        base = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK])
        if leg.lane_in == 0 and leg.midblock != "parked" and (leg.lane_change is None):
            c = base + fwd_vec(leg.heading) * along + right_vec(leg.heading) * (W.ROAD_HW - 1.0)
            _parked_at(b, c, leg.heading)
        else:
            c = base + fwd_vec(leg.heading) * along - right_vec(leg.heading) * (W.ROAD_HW - 1.0)
            _parked_at(b, c, OPPOSITE[leg.heading])


def _near_bystander(b: Builder, path: Path, leg: Leg, trace, rng: np.random.Generator):
    """A pedestrian standing on the right sidewalk ahead of the ego when it first brakes for an
    object on this leg, in the camera's view and nearer to the ego than that object; None
    when no object stops the ego here or no such spot exists."""
    from stages.synth.events import stimulus_events   # events imports the planner, not this module

    cls_of = {a.iid: a.cls for a in b.agents}
    onsets = [e.k0 for e in stimulus_events(trace, cls_of) if e.response == "stop" and e.risk[0] >= 0
              and leg.s_block <= trace.s[e.k0] <= leg.s_line + 2.0]
    if not onsets:
        return None
    k = onsets[0]                      # Test2's frame: the event's onset
    cause = next(a for a in b.agents if a.iid == int(trace.agent[k])) if trace.agent[k] >= 0 else None
    if cause is None or not cause.states()["present"][k]:
        return None
    ego = np.array([trace.x[k], trace.y[k]])
    d_cause = float(np.hypot(*(cause.states()["xy"][k] - ego)))
    h = leg.heading
    base = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK])
    along_ego = float((ego - base) @ fwd_vec(h))
    lat = float(rng.uniform(8.6, 9.8))                        # on the sidewalk, right of the road
    lat_gap = lat - float((ego - base) @ right_vec(h))
    fwd_lo = 1.6 * abs(lat_gap) + 2.0                         # well inside the 80 degree view
    fwd_hi = min(np.sqrt(max((d_cause - 2.5) ** 2 - lat_gap ** 2, 0.0)), -W.STOP_LINE - along_ego)
    if fwd_hi <= fwd_lo:
        return None
    p = base + fwd_vec(h) * (along_ego + float(rng.uniform(fwd_lo, fwd_hi))) + right_vec(h) * lat
    t_brake = k * DT
    pth = Path.from_points(np.stack([p, p - fwd_vec(h) * 8.0]))      # then walks off along the sidewalk
    plan = [(0.0, 0.0, 5.0), (t_brake + float(rng.uniform(6.0, 12.0)), float(rng.uniform(0.9, 1.3)), 5.0)]
    s = AG.schedule(b.n, max(t_brake - float(rng.uniform(4.0, 8.0)), 0.0), 0.0, 0.0, plan, s_end=pth.length - 0.05)
    return b.add("person", "bystander", pth, s, role="bystander", app=AG.make_person(rng))


def _arm_crosswalk(leg: Leg, arm_heading: str) -> tuple[np.ndarray, np.ndarray]:
    """Centre and walking direction of the crosswalk on the arm of intersection (i, j) that
    traffic heading ``arm_heading`` exits through."""
    c = np.array([leg.i * W.BLOCK, leg.j * W.BLOCK])
    mid = (W.CROSSWALK[0] + W.CROSSWALK[1]) / 2
    return c + fwd_vec(arm_heading) * mid, right_vec(arm_heading)


def _turn_ped(b: Builder, path: Path, leg: Leg, trace):
    rng = b.rng
    h = leg.heading
    causal_arm = leg.h_out                       # the arm the ego turns into
    other_arm = LEFT_OF[h] if leg.h_out == RIGHT_OF[h] else RIGHT_OF[h]
    # ego time at the exit crosswalk: the point of the path nearest the crosswalk centre
    cwc, r = _arm_crosswalk(leg, causal_arm)
    ss = np.arange(leg.s_line, leg.s_exit + 5.0, 0.5)
    pp = path.pos(ss)
    jn = int(np.argmin(np.hypot(*(pp - cwc).T)))
    s_conf = float(ss[jn])
    p_conf = pp[jn]
    t_conf = t_at(trace, s_conf - PL.EGO_LENGTH / 2 - 3.0)
    speed = float(rng.uniform(1.1, 1.5))
    lat_conf = float((p_conf - cwc) @ r)     # where the ego crosses, along the crosswalk
    side = 1.0 if rng.random() < 0.5 else -1.0
    p_from, p_to = cwc + r * side * 9.3, cwc - r * side * 9.3
    dist = abs(side * 9.3 - (lat_conf + side * 1.9))
    t_start = t_conf + float(rng.uniform(-0.3, 0.8)) - dist / speed
    # on a left turn, keep it simple: no right-turn pedestrian conflict is wanted on the
    # causal arm beyond this one
    if leg.maneuver == "L" or rng.random() < 0.75:
        _walk(b, p_from, p_to, t_start, speed, role="risk")
    # a pedestrian on the crosswalk the ego does not turn into, on it at the same time
    if leg.maneuver == "R" or rng.random() < 0.6:
        cwc2, r2 = _arm_crosswalk(leg, other_arm)
        side2 = 1.0 if rng.random() < 0.5 else -1.0
        sp2 = float(rng.uniform(1.1, 1.5))
        t2 = t_conf - float(rng.uniform(2.0, 5.0))
        _walk(b, cwc2 + r2 * side2 * 9.3, cwc2 - r2 * side2 * 9.3, t2, sp2, kind="pedestrian",
              role="other_crosswalk")


def _cross_vehicle(b: Builder, path: Path, leg: Leg, trace):
    rng = b.rng
    h = leg.heading
    from_left = rng.random() < 0.5
    hc = RIGHT_OF[h] if from_left else LEFT_OF[h]  # from the left means heading to our right
    lane = int(rng.integers(2))
    cp = Path.from_points(np.stack([lane_point(leg.i, leg.j, hc, lane, -90.0),
                                    lane_point(leg.i, leg.j, hc, lane, 90.0)]))
    # conflict: the ego path point nearest the crossing lane
    ss = np.arange(leg.s_line - 5, leg.s_exit + 5, 0.5)
    pp = path.pos(ss)
    lat = (pp - cp.pts[0]) @ right_vec(hc)
    jn = int(np.argmin(np.abs(lat)))
    s_conf = float(ss[jn])
    along_c = float((pp[jn] - cp.pts[0]) @ fwd_vec(hc))
    # it waits at its own line (the cross street yields) and pulls out when the ego is
    # about 10 m short of the conflict, so the ego has to stop and let it pass
    t_enter = t_at(trace, s_conf - PL.EGO_LENGTH / 2 - 10.0)
    cls = "bicycle" if rng.random() < 0.15 else b.vehicle_cls(0.4)
    app = b.appearance(cls)
    half_l, half_w = app["length"] / 2, app["width"] / 2  # not a column: Agent keyword arguments
    s_wait = 90.0 - W.STOP_LINE - half_l - 0.3
    d_enter = max(along_c - (PL.EGO_WIDTH / 2 + 0.4) - half_w - (s_wait + half_l), 0.5)
    a_go = float(rng.uniform(1.2, 1.8))
    t_go = t_enter + float(rng.uniform(-0.4, 0.4)) - np.sqrt(2 * d_enter / a_go)
    plan = [(0.0, 0.0, 2.0), (t_go, 9.0, a_go)]
    s = AG.schedule(b.n, max(t_go - 20.0, 0.0), s_wait, 0.0, plan, s_end=cp.length - 1)
    b.add(cls, "cross", cp, s, role="risk", app=app)


def _left_yield(b: Builder, path: Path, leg: Leg, trace):
    rng = b.rng
    h = leg.heading
    ho = OPPOSITE[h]
    lane = int(rng.integers(2))
    op = Path.from_points(np.stack([lane_point(leg.i, leg.j, ho, lane, -90.0),
                                    lane_point(leg.i, leg.j, ho, lane, 90.0)]))
    ss = np.arange(leg.s_line, leg.s_exit, 0.5)
    pp = path.pos(ss)
    lat = (pp - op.pts[0]) @ right_vec(ho)
    jn = int(np.argmin(np.abs(lat)))
    s_conf = float(ss[jn])
    along_c = float((pp[jn] - op.pts[0]) @ fwd_vec(ho))
    t_conf = t_at(trace, s_conf - PL.EGO_LENGTH / 2 - 2.0)
    v = float(rng.uniform(4.0, 5.5))
    s = b.timed_on_path(op, along_c, t_conf + float(rng.uniform(0.0, 0.8)), v)
    b.add(b.vehicle_cls(0.4), "oncoming_turn", op, s, role="risk")


def _cross_traffic_distractors(b: Builder, leg: Leg, trace, spec: W.WorldSpec):
    """Cross traffic that passes while the ego cannot conflict with it (ego stopped at red, or
    well before the ego arrives), and cross vehicles waiting at their own stop line."""
    rng = b.rng
    h = leg.heading
    ta = t_at(trace, leg.s_line - PL.EGO_LENGTH / 2)
    for hc in (LEFT_OF[h], RIGHT_OF[h]):
        lane = int(rng.integers(2))
        cp = Path.from_points(np.stack([lane_point(leg.i, leg.j, hc, lane, -90.0),
                                        lane_point(leg.i, leg.j, hc, lane, 90.0)]))
        if leg.element == "red_light":
            # pass the centre while the ego waits at its red light
            t_pass = ta + float(rng.uniform(-1.0, 2.0))
            s = b.timed_on_path(cp, 90.0, t_pass, float(rng.uniform(8, 11)))
            b.add(b.vehicle_cls(0.3), "cross_passed", cp, s)
        elif leg.control == W.SIGNAL:
            # waits at its red light (standing behind its stop line)
            s_wait = 90.0 - W.STOP_LINE - 3.5
            plan = [(0.0, 0.0, 2.0), (ta + 14.0, 9.0, 1.5)]
            s = AG.schedule(b.n, max(ta - 12.0, 0.0), s_wait, 0.0, plan, s_end=cp.length - 1)
            b.add(b.vehicle_cls(0.2), "cross_waiting", cp, s)
        elif rng.random() < 0.7:
            # passed well before the ego arrives
            t_pass = ta - float(rng.uniform(6.0, 9.0))
            s = b.timed_on_path(cp, 90.0, t_pass, float(rng.uniform(8, 11)))
            b.add(b.vehicle_cls(0.2), "cross_passed", cp, s)
