"""Pinhole camera of SynthHDD: intrinsics, pose and projection.

Conventions: world x east, y north, z up; camera OpenCV (x right, y down,
z forward).  Pixel (col, row) has its centre at integer coordinates (OpenCV's
fillConvexPoly convention), principal point at (W/2, H/2).  ``pitch`` > 0
tilts the camera down; ``yaw`` is the heading (0 = east, counter-clockwise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K (3, 3) for square pixels and the given horizontal field of view."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, src: tuple[int, int], dst: tuple[int, int]) -> np.ndarray:
    """K for an image resized from src (W, H) to dst (W, H)."""
    sx, sy = dst[0] / src[0], dst[1] / src[1]
    K2 = K.copy()
    K2[0] *= sx
    K2[1] *= sy
    return K2


def rotation_world_to_cam(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R (3, 3) with X_cam = R @ (X_world - C)."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    fwd = np.array([cy * cp, sy * cp, -sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(fwd, right)
    if roll:
        cr, sr = math.cos(roll), math.sin(roll)
        right, down = cr * right + sr * down, -sr * right + cr * down
    return np.stack([right, down, fwd])


@dataclass(frozen=True)
class Pose:
    """Camera pose: centre C (3,) world metres and R (3, 3) world->camera."""

    C: np.ndarray
    R: np.ndarray

    def to_cam(self, pts_w: np.ndarray) -> np.ndarray:
        """(..., 3) world -> (..., 3) camera."""
        return (pts_w - self.C) @ self.R.T


def project(K: np.ndarray, pts_c: np.ndarray) -> np.ndarray:
    """(..., 3) camera points with z > 0 -> (..., 2) pixel coords."""
    z = pts_c[..., 2:3]
    return (pts_c[..., :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
