"""Static world of SynthHDD: a Manhattan grid of two-lane-per-direction roads.

Design note
-----------
Roads run north-south at x = i*BLOCK and east-west at y = j*BLOCK.  Each road
has a raised median (lane separator), two 3.5 m lanes per direction, a dashed
lane divider (solid near intersections), solid edge lines, sidewalks, and a
service lane on every other north-south road.  Intersections carry zebra
crosswalks on all four arms and stop lines on the approach lanes; the median
tip near the crosswalk is a traffic island.  Mid-block crosswalks sit on some
blocks.  Traffic drives on the right.

The ground is periodic with period 2*BLOCK, so it is rasterised ONCE into a
top-down tile (colour + label, TILE_RES m/px) and the renderer samples it with
cv2.remap per frame: cost per frame is one remap instead of re-classifying
every ground pixel.  3D static objects (buildings, trees, traffic lights, stop
signs, other signs) are boxes generated per block from a hash of (seed, block),
so any region can be rebuilt from the WorldSpec alone (truth re-rendering).

Intersections are signalized, stop-controlled or uncontrolled; the scenario
builder overrides the type of the intersections on the ego route
(WorldSpec.controls), others get a type from their hash.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from schemas.labelspace import LABEL_INDEX

BLOCK = 120.0          # m between parallel road centre lines
MEDIAN_HW = 0.5        # median half width (m)
LANE_W = 3.5           # lane width (m)
ROAD_HW = MEDIAN_HW + 2 * LANE_W  # 7.5: half width of the carriageway
SIDEWALK_OUT = 11.0    # sidewalk from ROAD_HW to here
SERVICE_OUT = 14.5     # service lane from SIDEWALK_OUT to here (some roads)
CROSSWALK = (8.0, 11.5)  # crosswalk band, distance from intersection centre
STOP_LINE = 12.5       # stop line distance from intersection centre
ISLAND_END = 18.0      # median tip up to here is a traffic island
MIDBLOCK_CW = 60.0     # mid-block crosswalk offset from the intersection (parity-0 roads)
MIDBLOCK_HW = 1.75
TILE_RES = 0.1         # m per tile pixel
TILE_PERIOD = 2 * BLOCK

LANE_CENTERS = (MEDIAN_HW + 0.5 * LANE_W, MEDIAN_HW + 1.5 * LANE_W)  # offset right of centre

SIGNAL, STOP, UNCONTROLLED = "signal", "stop", "none"

# BGR colours
C_ROAD = (72, 70, 70)
C_SIDEWALK = (150, 152, 156)
C_GRASS = (62, 112, 74)
C_SERVICE = (98, 96, 96)
C_MARK = (222, 222, 222)
C_MEDIAN = (128, 146, 150)
C_ISLAND = (92, 150, 118)

_L = LABEL_INDEX


@dataclass(frozen=True)
class WorldSpec:
    """Everything needed to rebuild the static world (stored in camera.json)."""

    seed: int = 0
    # (i, j) -> control type for intersections the ego drives through
    controls: tuple = field(default_factory=tuple)  # tuple of (i, j, type)
    # (i, j) -> traffic light cycle offset (s) for signalized ones
    light_offsets: tuple = field(default_factory=tuple)  # tuple of (i, j, offset_s)
    cycle_s: float = 24.0   # full cycle: NS green, yellow, all red, EW green, yellow, all red

    def control(self, i: int, j: int) -> str:
        for ci, cj, kind in self.controls:
            if ci == i and cj == j:
                return kind
        h = _hash(self.seed, i, j, 17) % 3
        return (SIGNAL, STOP, UNCONTROLLED)[h]

    def light_offset(self, i: int, j: int) -> float:
        for ci, cj, off in self.light_offsets:
            if ci == i and cj == j:
                return off
        return float(_hash(self.seed, i, j, 23) % 1000) / 1000.0 * self.cycle_s

    def light_state(self, i: int, j: int, approach: str, t: float) -> str:
        """State for traffic heading ``approach`` (N/E/S/W) at time t (s)."""
        c = self.cycle_s
        green, yellow, allred = c / 2 - 4.0, 3.0, 1.0
        ph = (t + self.light_offset(i, j)) % c
        ns = approach in ("N", "S")
        if not ns:
            ph = (ph - c / 2) % c
        if ph < green:
            return "green"
        if ph < green + yellow:
            return "yellow"
        return "red"

    def to_json(self) -> dict:
        return {"seed": self.seed, "controls": [list(x) for x in self.controls],
                "light_offsets": [list(x) for x in self.light_offsets], "cycle_s": self.cycle_s}

    @classmethod
    def from_json(cls, d: dict) -> "WorldSpec":
        return cls(seed=int(d["seed"]), controls=tuple(tuple(x) for x in d["controls"]),
                   light_offsets=tuple((int(a), int(b), float(c)) for a, b, c in d["light_offsets"]),
                   cycle_s=float(d["cycle_s"]))


def _hash(*xs: int) -> int:
    """Deterministic small hash (Python's hash() is salted per process)."""
    h = 1469598103934665603
    for x in xs:
        h ^= (int(x) + 0x9E3779B9) & 0xFFFFFFFFFFFF
        h = (h * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h


# --------------------------------------------------------------------------- ground tile
@functools.lru_cache(maxsize=2)
def ground_tile(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Top-down ground raster of one period: (colour (N, N, 3) uint8 BGR, label (N, N) uint8).

    Tile pixel (r, c) covers world x = (c + 0.5) * TILE_RES, y = (r + 0.5) * TILE_RES
    modulo TILE_PERIOD.
    """
    n = int(round(TILE_PERIOD / TILE_RES))
    coord = (np.arange(n, dtype=np.float32) + 0.5) * TILE_RES
    X = coord[None, :]
    Y = coord[:, None]
    ox = (X + BLOCK / 2) % BLOCK - BLOCK / 2     # offset from nearest N-S road centre
    oy = (Y + BLOCK / 2) % BLOCK - BLOCK / 2     # offset from nearest E-W road centre
    par_x = (np.round(X / BLOCK).astype(np.int32) % 2)   # N-S road parity
    ax, ay = np.abs(ox), np.abs(oy)
    shape = (n, n)
    lab = np.full(shape, _L["background"], np.uint8)
    col = np.empty(shape + (3,), np.uint8)
    col[:] = C_GRASS

    def put(mask, label, colour):
        lab[mask] = label
        col[mask] = colour

    put((ax < SIDEWALK_OUT) | (ay < SIDEWALK_OUT), _L["sidewalk"], C_SIDEWALK)
    put((par_x == 0) & (ax >= SIDEWALK_OUT) & (ax < SERVICE_OUT) & (ay >= SERVICE_OUT),
        _L["service lane"], C_SERVICE)
    ns = (ax < ROAD_HW) & (ay >= ROAD_HW)   # north-south carriageway (outside the box)
    ew = (ay < ROAD_HW) & (ax >= ROAD_HW)
    box = (ax < ROAD_HW) & (ay < ROAD_HW)
    put(ns | ew | box, _L["road"], C_ROAD)
    # asphalt texture: low-frequency noise so that motion is visible
    rng = np.random.default_rng(_hash(seed, 99) % (2**32))
    import cv2

    tex = rng.normal(0, 1, (n // 8, n // 8)).astype(np.float32)
    tex = cv2.resize(cv2.GaussianBlur(tex, (0, 0), 1.5), (n, n), interpolation=cv2.INTER_LINEAR)
    road = lab == _L["road"]
    col[road] = np.clip(col[road].astype(np.float32) + 7 * tex[road][:, None], 0, 255).astype(np.uint8)

    for along, perp, arm in ((ay, ax, ns), (ax, ay, ew)):
        # along: distance from intersection centre along the road; perp: from road centre
        a, p = along, perp
        put(arm & (p < MEDIAN_HW) & (a >= STOP_LINE) & (a < ISLAND_END), _L["traffic island"], C_ISLAND)
        put(arm & (p < MEDIAN_HW) & (a >= ISLAND_END), _L["lane separator"], C_MEDIAN)
        dash = ((a % 9.0) < 3.0) | (a < 30.0)
        put(arm & (np.abs(p - (MEDIAN_HW + LANE_W)) < 0.075) & (a >= STOP_LINE) & dash,
            _L["lane marking"], C_MARK)
        put(arm & (np.abs(p - (ROAD_HW - 0.2)) < 0.08) & (a >= CROSSWALK[1]), _L["lane marking"], C_MARK)
        cw = arm & (a >= CROSSWALK[0]) & (a < CROSSWALK[1])
        lab[cw] = _L["crosswalk"]
        stripe = cw & ((p % 1.0) < 0.5) & (p > 0.3)
        col[stripe] = C_MARK
    # stop lines: only on approach lanes (traffic drives on the right)
    stop_ns = ns & (ay >= STOP_LINE) & (ay < STOP_LINE + 0.4) & (ax > MEDIAN_HW) & (ox * oy < 0)
    stop_ew = ew & (ax >= STOP_LINE) & (ax < STOP_LINE + 0.4) & (ay > MEDIAN_HW) & (ox * oy > 0)
    put(stop_ns | stop_ew, _L["lane marking"], C_MARK)
    # mid-block crosswalk on parity-0 N-S roads, between E-W roads j=0 and j=1 of the tile
    mb = ns & (par_x == 0) & (np.abs((Y % TILE_PERIOD) - MIDBLOCK_CW) < MIDBLOCK_HW) & (ax >= MEDIAN_HW)
    lab[mb] = _L["crosswalk"]
    col[mb & ((ox % 1.0) < 0.5)] = C_MARK
    return col, lab


def has_midblock_crosswalk(i: int, j: int) -> bool:
    """Mid-block crosswalk on N-S road i between intersections (i, j) and (i, j+1)?"""
    return i % 2 == 0 and j % 2 == 0


# --------------------------------------------------------------------------- static boxes
@dataclass
class StaticBoxes:
    """Axis-aligned static boxes: centre (M, 3), size (M, 3) = (dx, dy, dz), colour (M, 3)
    BGR uint8, label (M,) labelspace index, light (M,) index into ``lights`` or -1."""

    center: np.ndarray
    size: np.ndarray
    colour: np.ndarray
    label: np.ndarray
    light: np.ndarray
    lights: list  # (i, j, approach) per lamp box


def static_boxes(spec: WorldSpec, blocks_i: range, blocks_j: range) -> StaticBoxes:
    """Buildings, trees, poles, lights and signs for the given block range."""
    C, S, K, Lb, Li = [], [], [], [], []
    lights: list = []

    def add(c, s, k, lab, li=-1):
        C.append(c); S.append(s); K.append(k); Lb.append(lab); Li.append(li)

    for i in blocks_i:
        for j in blocks_j:
            rng = np.random.default_rng(_hash(spec.seed, i, j, 5) % (2**32))
            x0, y0 = i * BLOCK, j * BLOCK
            # buildings along the four sides of block (i, j) (its SW corner is intersection i, j)
            inner0 = SERVICE_OUT + 1.0
            inner1 = BLOCK - SERVICE_OUT - 1.0
            for side in range(4):
                pos = inner0
                while pos < inner1 - 6:
                    w = float(rng.uniform(10, 28))
                    w = min(w, inner1 - pos)
                    d = float(rng.uniform(10, 22))
                    h = float(rng.uniform(6, 32))
                    shade = rng.integers(90, 200)
                    colour = (int(shade * rng.uniform(0.7, 1.0)), int(shade * rng.uniform(0.75, 1.0)),
                              int(shade))
                    mid = pos + w / 2
                    if side == 0:   # south side, along x
                        c, s = (x0 + mid, y0 + inner0 + d / 2, h / 2), (w - 1, d, h)
                    elif side == 1:  # north side
                        c, s = (x0 + mid, y0 + inner1 - d / 2, h / 2), (w - 1, d, h)
                    elif side == 2:  # west side, along y
                        c, s = (x0 + inner0 + d / 2, y0 + mid, h / 2), (d, w - 1, h)
                    else:
                        c, s = (x0 + inner1 - d / 2, y0 + mid, h / 2), (d, w - 1, h)
                    add(c, s, colour, _L["background"])
                    pos += w + float(rng.uniform(0, 6))
            # trees on the sidewalk edge of the N-S road i (east side) and E-W road j (north side)
            for k in range(7):
                if rng.random() < 0.35:
                    continue
                along = 22.0 + k * 12.0 + float(rng.uniform(-2, 2))
                for (tx, ty) in ((x0 + SIDEWALK_OUT - 1.0, y0 + along), (x0 + along, y0 + SIDEWALK_OUT - 1.0),
                                 (x0 - SIDEWALK_OUT + 1.0, y0 + along)):
                    if rng.random() < 0.5:
                        continue
                    th = float(rng.uniform(2.0, 3.0))
                    cr = float(rng.uniform(2.0, 3.6))
                    add((tx, ty, th / 2), (0.35, 0.35, th), (40, 60, 80), _L["background"])
                    g = int(rng.integers(70, 130))
                    add((tx, ty, th + cr / 2), (cr, cr, cr), (40, g, 45), _L["background"])
            # a distractor sign on the east sidewalk
            if rng.random() < 0.5:
                sy = y0 + float(rng.uniform(30, 90))
                add((x0 + ROAD_HW + 1.2, sy, 1.2), (0.08, 0.08, 2.4), (150, 150, 150), _L["traffic sign"])
                add((x0 + ROAD_HW + 1.2, sy, 2.6), (0.05, 0.6, 0.6), (170, 90, 30), _L["traffic sign"])
            # the intersection (i, j) furniture
            kind = spec.control(i, j)
            # approach heading -> (pole position for the far-right corner, face normal axis)
            appr = {"N": (1, 1), "S": (-1, -1), "E": (1, -1), "W": (-1, 1)}
            for a, (sx, sy) in appr.items():
                if kind == SIGNAL:
                    # pole on the far-right corner, head hanging over the approach lanes
                    if a in ("N", "S"):
                        px, py = x0 + sx * (ROAD_HW + 1.0), y0 + sy * (CROSSWALK[1] + 0.8)
                        add((px, py, 2.5), (0.25, 0.25, 5.0), (60, 60, 60), _L["traffic light"])
                        hx = x0 + sx * (MEDIAN_HW + LANE_W)
                        add((hx, py, 5.2), (2 * LANE_W + 1.5, 0.2, 0.2), (60, 60, 60), _L["traffic light"])
                        add((hx, py - sy * 0.1, 4.6), (0.4, 0.35, 1.1), (30, 30, 30), _L["traffic light"],
                            len(lights))
                    else:
                        px, py = x0 + sx * (CROSSWALK[1] + 0.8), y0 + sy * (ROAD_HW + 1.0)
                        add((px, py, 2.5), (0.25, 0.25, 5.0), (60, 60, 60), _L["traffic light"])
                        hy = y0 + sy * (MEDIAN_HW + LANE_W)
                        add((px, hy, 5.2), (0.2, 2 * LANE_W + 1.5, 0.2), (60, 60, 60), _L["traffic light"])
                        add((px - sx * 0.1, hy, 4.6), (0.35, 0.4, 1.1), (30, 30, 30), _L["traffic light"],
                            len(lights))
                    lights.append((i, j, a))
                elif kind == STOP:
                    # sign at the near-right corner of the approach
                    if a in ("N", "S"):
                        px, py = x0 + sx * (ROAD_HW + 0.8), y0 - sy * (STOP_LINE + 0.5)
                        add((px, py, 1.1), (0.08, 0.08, 2.2), (150, 150, 150), _L["traffic sign"])
                        add((px, py, 2.5), (0.75, 0.05, 0.75), (30, 30, 200), _L["traffic sign"])
                    else:
                        px, py = x0 - sx * (STOP_LINE + 0.5), y0 + sy * (ROAD_HW + 0.8)
                        add((px, py, 1.1), (0.08, 0.08, 2.2), (150, 150, 150), _L["traffic sign"])
                        add((px, py, 2.5), (0.05, 0.75, 0.75), (30, 30, 200), _L["traffic sign"])
    return StaticBoxes(center=np.asarray(C, np.float64), size=np.asarray(S, np.float64),
                       colour=np.asarray(K, np.uint8), label=np.asarray(Lb, np.uint8),
                       light=np.asarray(Li, np.int32), lights=lights)


LAMP_BGR = {"red": (40, 40, 255), "yellow": (40, 220, 255), "green": (90, 255, 60)}
