"""Ego planner and controller: IDM against the most constraining object on the planned path.

Design note
-----------
The ego follows its route Path (lane changes and turns are part of the route;
the intention decides which path that is).  Each 0.1 s step it builds the
corridor = the next LOOKAHEAD metres of its planned path, ego half width plus a
margin, and collects constraints:

* agents in the corridor now (aligned -> a leader with its speed; crossing or
  static -> a standing obstacle), or predicted (constant velocity, 4 s) to
  enter it before the ego has cleared the conflict and still be there when the
  ego arrives (-> a standing obstacle at the conflict point);
* red / yellow lights of signalized approaches, and stop lines of stop signs
  until the ego has stood still at the line for STOP_SIGN_WAIT seconds.

Each constraint gives an IDM acceleration; the command is the minimum with the
free-road term (curvature-limited desired speed).  The constraint that gives
the minimum, if it undercuts the free term by BIND_MARGIN, is *binding*: its
agent is the risk object and its kind the cause.  Because the intention
changes the path, a pedestrian on the left crosswalk is in the corridor when
turning left and not when turning right.

Deviation: a parked vehicle that intrudes into the ego lane (but leaves room)
makes the planner shift the path left around it (a cosine bump); that shift is
a function of which parked vehicles exist, so the counterfactual without the
vehicle has no deviation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.synth.agents import DT
from stages.synth.paths import Path

EGO_LENGTH, EGO_WIDTH = 4.6, 1.85
V_DESIRED = 11.5      # m/s
A_MAX, B_COMF = 1.6, 2.2
S0, T_HEAD = 2.0, 1.3
A_LAT = 1.8           # m/s^2 in turns
LOOKAHEAD = 60.0      # m
HORIZON = np.arange(0.0, 4.01, 0.5)  # s: prediction horizon for crossing agents
BIND_MARGIN = 0.3     # m/s^2
STOP_SIGN_WAIT = 1.2  # s standing at the line
DEVIATE_SPEED = 6.0
KIND_CODES = ("none", "lead", "crossing", "light", "sign")


@dataclass
class Control:
    """A controlled stop line on the route: s_line (ego centre arc length where the ego front
    reaches the line), kind signal/stop/none, intersection (i, j), approach heading."""

    s_line: float
    kind: str
    i: int
    j: int
    approach: str


@dataclass
class AgentArrays:
    """All agents' states over time: xy (A, n, 2), yaw (A, n), speed (A, n), present (A, n),
    half (A, 2) half length/width, iid (A,), is_person (A,), parked (A,) bool."""

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    half: np.ndarray
    iid: np.ndarray
    is_person: np.ndarray
    parked: np.ndarray

    @staticmethod
    def build(agents: list, n: int) -> "AgentArrays":
        if not agents:
            z = np.zeros((0, n))
            return AgentArrays(np.zeros((0, n, 2)), z, z, z.astype(bool), np.zeros((0, 2)),
                               np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool))
        st = [a.states() for a in agents]
        return AgentArrays(
            xy=np.stack([s["xy"] for s in st]), yaw=np.stack([s["yaw"] for s in st]),  # not a column: a states() key
            speed=np.stack([s["speed"] for s in st]), present=np.stack([s["present"] for s in st]),
            half=np.array([[a.length / 2, a.width / 2] for a in agents]),
            iid=np.array([a.iid for a in agents], np.int64),
            is_person=np.array([a.cls == "person" for a in agents]),
            parked=np.array([a.kind == "parked" for a in agents]))


@dataclass
class Route:
    path: Path
    controls: list = field(default_factory=list)
    caps: list = field(default_factory=list)  # (s_from, s_to, v_max): caution zones

    def v_allow(self, offset: np.ndarray | None = None) -> np.ndarray:
        """(N,) m/s allowed at each path point (curvature, caution zones, braking)."""
        return speed_limits(self.path, np.zeros(len(self.path.s)) if offset is None else offset, self.caps)


def speed_limits(path: Path, offset: np.ndarray, caps=()) -> np.ndarray:
    """Allowed speed per path point: curvature limit, caution zones and deviation cap, then a
    backward pass so that the ego can brake comfortably to every limit ahead."""
    kappa = path.curvature()
    v = np.minimum(V_DESIRED, np.sqrt(A_LAT / np.maximum(kappa, 1e-6)))
    for s0, s1, vmax in caps:
        v[(path.s >= s0) & (path.s <= s1)] = np.minimum(v[(path.s >= s0) & (path.s <= s1)], vmax)
    v = np.where(np.abs(offset) > 0.05, np.minimum(v, DEVIATE_SPEED), v)
    ds = np.diff(path.s)
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * 1.2 * ds[k]))
    return v


def deviation_offsets(path: Path, ag: AgentArrays, removed: set) -> tuple[np.ndarray, dict]:
    """Leftward offset (N,) m around parked vehicles that intrude into the ego lane, and
    {iid: (s_from, s_to)} for the vehicles that cause a deviation."""
    off = np.zeros(len(path.s))
    causes = {}
    yaw_path = path.heading(path.s)
    for a in range(len(ag.iid)):
        if not ag.parked[a] or int(ag.iid[a]) in removed:
            continue
        k = int(np.argmax(ag.present[a]))
        p = ag.xy[a, k]
        d = np.hypot(*(path.pts - p).T)
        j = int(np.argmin(d))
        if d[j] > 6.0:
            continue
        # signed lateral offset, positive = right of the path
        h = yaw_path[j]
        rvec = np.array([np.sin(h), -np.cos(h)])
        lat = float((p - path.pts[j]) @ rvec)
        inner = lat - ag.half[a, 1]  # parked car edge nearest the path
        need = EGO_WIDTH / 2 + 0.45
        if lat <= 0 or inner >= need or inner < -0.3:
            continue
        shift = need - inner
        s_c = path.s[j]
        s0, s1 = s_c - ag.half[a, 0] - 14.0, s_c + ag.half[a, 0] + 9.0
        ramp_in, ramp_out = 10.0, 7.0
        s = path.s
        bump = np.zeros_like(s)
        up = (s >= s0) & (s < s0 + ramp_in)
        bump[up] = (1 - np.cos(np.pi * (s[up] - s0) / ramp_in)) / 2
        bump[(s >= s0 + ramp_in) & (s <= s1 - ramp_out)] = 1.0
        dn = (s > s1 - ramp_out) & (s <= s1)
        bump[dn] = (1 + np.cos(np.pi * (s[dn] - (s1 - ramp_out)) / ramp_out)) / 2
        off = np.maximum(off, shift * bump)
        causes[int(ag.iid[a])] = (s0, s1)
    return off, causes


@dataclass
class EgoTrace:
    """Per step (n,): s, v, a, x, y, yaw, offset (m, left), kind (int code into KIND_CODES),
    agent (binding agent iid or -1), plus deviation causes {iid: (s_from, s_to)}."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    offset: np.ndarray
    kind: np.ndarray
    agent: np.ndarray
    deviations: dict


def _idm(v, gap, v_lead, v0):
    gap = np.maximum(gap, 0.1)
    s_star = S0 + np.maximum(0.0, v * T_HEAD + v * (v - v_lead) / (2 * np.sqrt(A_MAX * B_COMF)))
    return A_MAX * (1 - (v / max(v0, 0.5)) ** 4 - (s_star / gap) ** 2)


@dataclass
class _SimSetup:
    """What stays fixed over a simulation: the path with its deviation offset (N,), allowed speeds (N,),
    headings (N,), left normals (N, 2) and deviated points (N, 2); the corridor stride (path points per
    ~1 m); and the AgentArrays fields (but parked) of the agents that are not removed."""

    path: Path
    offset: np.ndarray
    v_allow: np.ndarray
    yaw_path: np.ndarray
    nrm: np.ndarray
    pts: np.ndarray
    stride: int
    iid: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    half: np.ndarray
    is_person: np.ndarray


def _sim_setup(route: Route, ag: AgentArrays, removed: frozenset) -> tuple[_SimSetup, dict]:
    """The fixed state of a simulation without the removed agents, and its deviation causes."""
    path = route.path
    offset, deviations = deviation_offsets(path, ag, set(removed))
    v_allow = route.v_allow(offset)
    keep = np.array([int(i) not in removed for i in ag.iid], bool)
    yaw_path = path.heading(path.s)
    nrm = np.stack([-np.sin(yaw_path), np.cos(yaw_path)], -1)  # left normals (N, 2)
    pts = path.pts + nrm * offset[:, None]                      # deviated path (N, 2)
    step = float(path.s[1] - path.s[0])
    stride = max(int(round(1.0 / step)), 1)                      # corridor sampled every ~1 m
    return _SimSetup(path=path, offset=offset, v_allow=v_allow, yaw_path=yaw_path, nrm=nrm, pts=pts,
                     stride=stride, iid=ag.iid[keep], xy=ag.xy[keep], yaw=ag.yaw[keep], speed=ag.speed[keep],
                     present=ag.present[keep], half=ag.half[keep], is_person=ag.is_person[keep]), deviations


def _control_constraints(route: Route, world, s: float, v: float, t: float, signs: dict) -> list:
    """Constraints (gap, v_lead, kind code, -1) of the lights and stop signs ahead; counts stood time into signs."""
    cons = []
    for c in route.controls:
        gap = c.s_line - (s + EGO_LENGTH / 2)
        if gap < -0.5 or gap > LOOKAHEAD:
            continue
        if c.kind == "signal":
            st = world.light_state(c.i, c.j, c.approach, t)
            if st == "red" or (st == "yellow" and gap > v * v / (2 * 3.0) + 1.0):
                cons.append((gap + S0 * 0.5, 0.0, 3, -1))
        elif c.kind == "stop":
            waited = signs.get(c.s_line, 0.0)
            if waited < STOP_SIGN_WAIT:
                cons.append((gap + S0 * 0.5, 0.0, 4, -1))
                if v < 0.6 and gap < 4.0:
                    signs[c.s_line] = waited + DT
    return cons


def _corridor(su: _SimSetup, front: float) -> np.ndarray:
    """Indices of the path points sampled along the next LOOKAHEAD m from the ego front."""
    j0 = min(int(np.searchsorted(su.path.s, front)), len(su.path.s) - 1)
    j1 = min(int(np.searchsorted(su.path.s, front + LOOKAHEAD)), len(su.path.s))
    return np.arange(j0, max(j1, j0 + 1), su.stride)


def _predicted_overlaps(su: _SimSetup, ia: np.ndarray, k: int, cidx: np.ndarray) -> tuple:
    """For agents ia at constant velocity over HORIZON: nearest corridor point jm, heading difference
    dpsi, half extent along the path e_along, inside the corridor (all (a, T)), and speed (a,)."""
    C = su.pts[cidx]                                     # (Nc, 2) corridor centre
    Ch = su.yaw_path[cidx]
    P = su.xy[ia, k]                                     # (a, 2)
    yaw = su.yaw[ia, k]
    sp = su.speed[ia, k]
    V = np.stack([np.cos(yaw), np.sin(yaw)], -1) * sp[:, None]
    Pt = P[:, None, :] + V[:, None, :] * HORIZON[None, :, None]   # (a, T, 2)
    d = np.hypot(Pt[..., None, 0] - C[None, None, :, 0], Pt[..., None, 1] - C[None, None, :, 1])
    jm = d.argmin(-1)                                  # (a, T)
    dmin = np.take_along_axis(d, jm[..., None], -1)[..., 0]
    dpsi = yaw[:, None] - Ch[jm]
    hl, hwa = su.half[ia, 0][:, None], su.half[ia, 1][:, None]
    e_perp = np.abs(hl * np.sin(dpsi)) + np.abs(hwa * np.cos(dpsi))
    e_along = np.abs(hl * np.cos(dpsi)) + np.abs(hwa * np.sin(dpsi))
    margin = np.where(su.is_person[ia], 0.9, 0.4)[:, None]
    hw = EGO_WIDTH / 2
    inside = dmin < hw + e_perp + margin               # (a, T)
    # the first corridor point is the ego front: things beside or behind the ego
    # are not on its path ahead
    inside &= ~((jm == 0) & (dmin > hw + e_perp))
    return jm, dpsi, e_along, inside, sp


def _agent_constraints(su: _SimSetup, k: int, s: float, v: float, yielding: set) -> tuple[list, set]:
    """Constraints (gap, v_lead, kind code, iid) of the agents on or entering the corridor at step k, and
    the agents now yielded to."""
    ia = np.nonzero(su.present[:, k])[0]
    if not len(ia):
        return [], yielding  # nobody around: the yield decisions carry over
    front = s + EGO_LENGTH / 2
    cidx = _corridor(su, front)
    jm, dpsi, e_along, inside, sp = _predicted_overlaps(su, ia, k, cidx)
    Cs = su.path.s[cidx]
    cons, now_yield = [], set()
    for r in np.nonzero(inside.any(1))[0]:
        aid = int(su.iid[ia[r]])
        tin = int(np.argmax(inside[r]))
        gap = Cs[jm[r, tin]] - front - e_along[r, tin]
        cosd = np.cos(dpsi[r, tin])
        if cosd > 0.7:   # same direction: a leader (or one cutting in)
            cons.append((gap, sp[r] * cosd, 1, aid))
            continue
        t_arrive = max(gap, 0.0) / max(v, 0.5)
        after = inside[r, tin:]
        t_out = HORIZON[tin + int(np.argmin(after))] if not after.all() else np.inf
        slack = 1.2 if su.is_person[ia[r]] else 0.6
        if t_out < t_arrive - slack and aid not in yielding:
            continue   # it will be gone before the ego gets there
        if tin > 0 and aid not in yielding:
            t_clear = (max(gap, 0.0) + 2 * e_along[r, tin] + EGO_LENGTH + 1.0) / max(v, 0.5)
            if t_clear < HORIZON[tin] - 0.5:
                continue   # the ego passes before it arrives
        now_yield.add(aid)
        cons.append((gap, 0.0, 2, aid))
    return cons, now_yield


def _step_decision(route: Route, world, su: _SimSetup, k: int, s: float, v: float, signs: dict,
                   yielding: set) -> tuple[float, int, int, set]:
    """Step k's acceleration, binding kind code and agent (0, -1 if none binds), and the agents yielded to."""
    v0 = float(np.interp(s, su.path.s, su.v_allow))
    a_free = A_MAX * (1 - (v / max(v0, 0.5)) ** 4)
    cons = _control_constraints(route, world, s, v, k * DT, signs)
    agent_cons, yielding = _agent_constraints(su, k, s, v, yielding)
    best_a, best_kind, best_agent = a_free, 0, -1
    for gap, vl, kc, aid in cons + agent_cons:
        acc = _idm(v, gap, vl, v0)
        if acc < best_a:
            best_a, best_kind, best_agent = acc, kc, aid
    acc = float(np.clip(best_a, -7.0, A_MAX))
    if best_a < a_free - BIND_MARGIN:
        return acc, best_kind, best_agent, yielding
    return acc, 0, -1, yielding


def _integrate(s: float, v: float, acc: float, s_max: float) -> tuple[float, float]:
    """Arc length and speed one step DT later under acceleration acc (speed >= 0, s <= s_max)."""
    v_new = max(v + acc * DT, 0.0)
    return min(s + 0.5 * (v + v_new) * DT, s_max), v_new


def _trace_pose(su: _SimSetup, ss: np.ndarray, sl: slice, n: int) -> tuple[np.ndarray, ...]:
    """(n,) x, y, yaw and left offset on the deviated path at the arc lengths ss[sl] (0 outside sl)."""
    path, offset, nrm = su.path, su.offset, su.nrm
    pos = path.pos(ss[sl]) + np.stack([np.interp(ss[sl], path.s, nrm[:, 0]),
                                       np.interp(ss[sl], path.s, nrm[:, 1])], -1) * \
        np.interp(ss[sl], path.s, offset)[:, None]
    x = np.zeros(n); y = np.zeros(n); yw = np.zeros(n); off = np.zeros(n)
    x[sl], y[sl] = pos[:, 0], pos[:, 1]
    dof = np.gradient(offset, path.s)
    yw[sl] = path.heading(ss[sl]) + np.arctan(np.interp(ss[sl], path.s, dof))
    off[sl] = np.interp(ss[sl], path.s, offset)
    return x, y, yw, off


def simulate(route: Route, ag: AgentArrays, world, n: int, removed: frozenset = frozenset(),
             k0: int = 0, s_init: float = 0.0, v_init: float = 8.0, k1: int | None = None,
             sign_state: dict | None = None) -> EgoTrace:
    """Simulate the ego from step k0 (state s_init, v_init) to k1 (exclusive)."""
    k1 = n if k1 is None else k1
    su, deviations = _sim_setup(route, ag, removed)
    ss, vs, acs = np.zeros(n), np.zeros(n), np.zeros(n)
    kind = np.zeros(n, np.int8)
    agent = np.full(n, -1, np.int64)
    s, v = s_init, v_init
    signs = dict(sign_state or {})  # s_line -> seconds stood at the line
    yielding: set = set()           # agents the ego has decided to yield to (hysteresis)
    for k in range(k0, k1):
        acc, kind[k], agent[k], yielding = _step_decision(route, world, su, k, s, v, signs, yielding)
        ss[k], vs[k], acs[k] = s, v, acc
        s, v = _integrate(s, v, acc, su.path.length - 0.01)
    x, y, yw, off = _trace_pose(su, ss, slice(k0, k1), n)
    return EgoTrace(s=ss, v=vs, a=acs, x=x, y=y, yaw=yw, offset=off, kind=kind, agent=agent,
                    deviations=deviations)


def sign_state_at(route: Route, trace: EgoTrace, k0: int) -> dict:
    """Seconds the ego had stood at each stop-sign line before step k0 (as simulate counts)."""
    out = {}
    for c in route.controls:
        if c.kind != "stop":
            continue
        gap = c.s_line - (trace.s[:k0] + EGO_LENGTH / 2)
        stood = (trace.v[:k0] < 0.6) & (gap < 4.0) & (gap >= -0.5)
        out[c.s_line] = min(float(stood.sum()) * DT, STOP_SIGN_WAIT)
    return out


def merge(old: EgoTrace, new: EgoTrace, k0: int) -> EgoTrace:
    """Steps before k0 from old, from k0 on from new."""
    f = {}
    for name in ("s", "v", "a", "x", "y", "yaw", "offset", "kind", "agent"):
        a = getattr(old, name).copy()
        a[k0:] = getattr(new, name)[k0:]
        f[name] = a
    return EgoTrace(**f, deviations=new.deviations)
