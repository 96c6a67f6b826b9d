"""Polyline paths on the road grid: lanes, turns, lane changes, crosswalk walks.

Design note
-----------
Everything that moves follows a Path: a dense polyline (~0.5 m spacing) with
cumulative arc length, so position and heading at any arc length are two
np.interp calls and the ego's "planned path" is just the slice ahead of it.
Headings are compass letters N/E/S/W; ``lane_point`` gives a point in a lane
of a road relative to an intersection (traffic drives on the right, lane 0 is
next to the median).  Turns are cubic Bezier curves from the approach stop
line to the same distance on the exit arm, which keeps the curve inside the
intersection and crossing both crosswalks as a real turn does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.synth import world as W

DIRS = {"N": (0.0, 1.0), "E": (1.0, 0.0), "S": (0.0, -1.0), "W": (-1.0, 0.0)}
LEFT_OF = {"N": "W", "W": "S", "S": "E", "E": "N"}
RIGHT_OF = {v: k for k, v in LEFT_OF.items()}
OPPOSITE = {"N": "S", "S": "N", "E": "W", "W": "E"}


def right_vec(h: str) -> np.ndarray:
    dx, dy = DIRS[h]
    return np.array([dy, -dx])


def fwd_vec(h: str) -> np.ndarray:
    return np.array(DIRS[h])


def lane_offset(lane: int) -> float:
    return W.LANE_CENTERS[lane]


def lane_point(i: int, j: int, heading: str, lane: int, along: float) -> np.ndarray:
    """Point in ``lane`` of traffic heading ``heading`` at signed distance ``along`` from
    intersection (i, j) (negative = before it)."""
    c = np.array([i * W.BLOCK, j * W.BLOCK])
    return c + fwd_vec(heading) * along + right_vec(heading) * lane_offset(lane)


@dataclass
class Path:
    """Dense polyline: pts (N, 2) world m, s (N,) cumulative arc length m."""

    pts: np.ndarray
    s: np.ndarray

    @staticmethod
    def from_points(pts: np.ndarray, step: float = 0.5) -> "Path":
        pts = np.asarray(pts, float)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        keep = np.concatenate([[True], seg > 1e-6])
        pts = pts[keep]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        n = max(int(np.ceil(s[-1] / step)) + 1, 2)
        ss = np.linspace(0.0, s[-1], n)
        return Path(np.stack([np.interp(ss, s, pts[:, 0]), np.interp(ss, s, pts[:, 1])], -1), ss)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pos(self, s) -> np.ndarray:
        s = np.asarray(s, float)
        return np.stack([np.interp(s, self.s, self.pts[:, 0]), np.interp(s, self.s, self.pts[:, 1])], -1)

    def heading(self, s) -> np.ndarray:
        """Yaw (rad, 0 = east) at arc length s, from a central difference."""
        s = np.asarray(s, float)
        a, b = self.pos(np.clip(s - 0.5, 0, self.length)), self.pos(np.clip(s + 0.5, 0, self.length))
        d = b - a
        return np.arctan2(d[..., 1], d[..., 0])

    def curvature(self) -> np.ndarray:
        """(N,) |curvature| 1/m at the path points."""
        yaw = np.unwrap(self.heading(self.s))
        return np.abs(np.gradient(yaw, self.s))


def bezier(p0, p1, p2, p3, n: int = 40) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + t ** 3 * p3


def turn_points(i: int, j: int, h_in: str, lane_in: int, h_out: str, lane_out: int) -> np.ndarray:
    """Curve through intersection (i, j) from the stop line of (h_in, lane_in) to the same
    distance out on (h_out, lane_out).  Straight if h_out == h_in."""
    p0 = lane_point(i, j, h_in, lane_in, -W.STOP_LINE)
    # exit point: measured from the centre along the exit heading
    p3 = lane_point(i, j, h_out, lane_out, W.STOP_LINE)
    if h_in == h_out:
        return np.stack([p0, p3])
    k = 0.55 * np.linalg.norm(p3 - p0) / np.sqrt(2)
    return bezier(p0, p0 + fwd_vec(h_in) * k, p3 - fwd_vec(h_out) * k, p3)


def lane_change_points(p_start: np.ndarray, heading: str, dlat: float, length: float, n: int = 30) -> np.ndarray:
    """Smooth (cosine) lateral shift of dlat metres to the right over ``length`` metres."""
    t = np.linspace(0, 1, n)[:, None]
    lat = dlat * (1 - np.cos(np.pi * t)) / 2
    return p_start + fwd_vec(heading) * (t * length) + right_vec(heading) * lat
