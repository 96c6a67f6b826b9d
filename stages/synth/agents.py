"""Non-ego agents: appearance (a few boxes each) and scripted trajectories.

Design note
-----------
Other agents follow pre-planned trajectories along their Path: an arc length
per simulation step, built from a speed schedule (target speeds with bounded
acceleration).  Their plans already respect their own conflicts (the scenario
builder times them), and they never react to the ego.  That is what makes the
counterfactual cheap and clean: removing object k leaves every other
trajectory unchanged, and only the ego is re-simulated.

Appearance is varied per agent (colour, size, cabin, cargo box, clothing) and
stored as parts (boxes in the agent frame: x forward, y left, z up from the
ground) so the truth re-renderer can rebuild it exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.labelspace import LABEL_INDEX
from stages.synth.paths import Path

DT = 0.1  # s, simulation step (independent of the video fps)

VEHICLE_COLOURS = [(30, 30, 30), (230, 230, 230), (40, 40, 170), (160, 60, 30), (120, 120, 125),
                   (40, 110, 40), (30, 150, 200), (90, 40, 90), (200, 200, 180), (60, 80, 120)]


@dataclass
class Agent:
    """One agent.  s: (n_steps,) arc length along path per step, NaN when absent."""

    iid: int
    cls: str            # schemas.labelspace.THING_CLASSES name
    kind: str           # behaviour: lead, adjacent, cross, oncoming, parked, pedestrian, cyclist, ...
    path: Path
    s: np.ndarray
    length: float
    width: float
    height: float
    parts: list = field(default_factory=list)  # (label, (b,g,r), cx, cy, cz, l, w, h)
    role: str = ""      # scenario role (for tests and debugging): "risk" if designed to be causal

    def states(self) -> dict:
        """Per-step arrays: xy (n, 2), yaw (n,), speed (n,), present (n,) bool."""
        present = ~np.isnan(self.s)
        s = np.where(present, self.s, 0.0)
        xy = self.path.pos(s)
        yaw = self.path.heading(s)
        speed = np.zeros_like(s)
        speed[1:] = np.abs(np.diff(s)) / DT
        speed[~present] = 0.0
        return {"xy": xy, "yaw": yaw, "speed": np.nan_to_num(speed), "present": present}


def schedule(n: int, t_on: float, s0: float, v0: float, plan: list, t_off: float | None = None,
             s_end: float | None = None) -> np.ndarray:
    """Arc length per step for a speed plan.

    plan: list of (t, v_target, accel) — from time t the speed moves toward
    v_target with |a| <= accel.  Present from t_on until t_off or until s_end.
    """
    out = np.full(n, np.nan)
    s, v = s0, v0
    plan = sorted(plan)
    target, acc = v0, 1.0
    pi = 0
    for k in range(n):
        t = k * DT
        while pi < len(plan) and plan[pi][0] <= t:
            _, target, acc = plan[pi]
            pi += 1
        if t < t_on:
            continue
        if t_off is not None and t >= t_off:
            break
        if s_end is not None and s > s_end:
            break
        out[k] = s
        dv = np.clip(target - v, -acc * DT, acc * DT)
        v_new = max(v + dv, 0.0)
        s += 0.5 * (v + v_new) * DT
        v = v_new
    return out


def make_vehicle(rng: np.random.Generator, cls: str = "car") -> dict:
    """Dimensions and parts of a vehicle of class car / truck / bus."""
    colour = VEHICLE_COLOURS[int(rng.integers(len(VEHICLE_COLOURS)))]
    colour = tuple(int(np.clip(c * rng.uniform(0.85, 1.15), 0, 255)) for c in colour)
    glass = (45, 40, 35)
    lab = LABEL_INDEX[cls]
    if cls == "car":
        L, Wd, H = rng.uniform(4.0, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.65)
        body_h = H * 0.55
        parts = [(lab, colour, 0.0, 0.0, body_h / 2 + 0.15, L, Wd, body_h),
                 (lab, glass, -0.15 * L, 0.0, body_h + 0.15 + (H - body_h - 0.15) / 2, 0.5 * L, Wd * 0.9,
                  H - body_h - 0.15)]
    elif cls == "truck":
        L, Wd, H = rng.uniform(7.0, 10.0), 2.4, rng.uniform(3.0, 3.6)
        cab = 2.2
        cargo = tuple(int(c) for c in rng.integers(120, 240, 3))
        parts = [(lab, colour, L / 2 - cab / 2, 0.0, 1.3, cab, Wd, 2.6),
                 (lab, cargo, -cab / 2 - 0.1, 0.0, 0.5 + (H - 0.5) / 2, L - cab - 0.2, Wd, H - 0.5)]
    elif cls == "bus":
        L, Wd, H = rng.uniform(10.5, 12.5), 2.5, 3.1
        parts = [(lab, colour, 0.0, 0.0, 0.3 + 1.0, L, Wd, 2.0),
                 (lab, glass, 0.0, 0.0, 2.3 + 0.4, L * 0.97, Wd * 0.97, 0.8)]
    else:
        raise ValueError(f"make_vehicle: unknown class {cls!r}")
    return {"length": float(L), "width": float(Wd), "height": float(H), "parts": _f(parts)}


def make_person(rng: np.random.Generator) -> dict:
    h = float(rng.uniform(1.55, 1.9))
    shirt = tuple(int(c) for c in rng.integers(20, 230, 3))
    pants = tuple(int(c) for c in rng.integers(20, 120, 3))
    skin = tuple(int(c) for c in (np.array([140, 170, 210]) * rng.uniform(0.5, 1.0)))
    lab = LABEL_INDEX["person"]
    legs, torso, head = 0.47 * h, 0.35 * h, 0.18 * h
    parts = [(lab, pants, 0.0, 0.0, legs / 2, 0.3, 0.4, legs),
             (lab, shirt, 0.0, 0.0, legs + torso / 2, 0.3, 0.5, torso),
             (lab, skin, 0.0, 0.0, legs + torso + head / 2, 0.22, 0.2, head)]
    return {"length": 0.3, "width": 0.5, "height": h, "parts": _f(parts)}


def make_cyclist(rng: np.random.Generator) -> dict:
    bike = tuple(int(c) for c in rng.integers(20, 230, 3))
    shirt = tuple(int(c) for c in rng.integers(20, 230, 3))
    lb, lp = LABEL_INDEX["bicycle"], LABEL_INDEX["person"]
    parts = [(lb, bike, 0.0, 0.0, 0.45, 1.75, 0.15, 0.9),
             (lp, shirt, -0.15, 0.0, 1.25, 0.45, 0.45, 0.7),
             (lp, (90, 120, 170), -0.1, 0.0, 1.72, 0.22, 0.22, 0.24)]
    return {"length": 1.75, "width": 0.5, "height": 1.84, "parts": _f(parts)}


def _f(parts):
    return [(int(p[0]), tuple(int(c) for c in p[1]), *[float(x) for x in p[2:]]) for p in parts]
