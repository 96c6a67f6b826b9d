"""Pinhole camera: intrinsics at any map size, unprojection and flat-ground depth.

Conventions (shared by `depth`, `unproject` and `graphs`):

- Camera coordinates are OpenCV's: x right, y down, z forward (optical axis).
  "Depth" everywhere means the z coordinate (metres for metric depth), which is
  what the paper's unprojection needs: ``[x y z]^T = z * K^-1 [u v 1]^T``.
- Pixel coordinates are OpenCV's (and SynthHDD's): the centre of pixel
  (col i, row j) is at ``(i, j)``; a coordinate ``u`` falls in pixel
  ``round(u)``.  Resizing a map by ``s`` scales ``fx, fy, cx, cy`` by ``s``
  (the half-pixel this ignores is far below depth noise).
- Pitch is the downward tilt of the optical axis (positive = looking down).
  World "down" expressed in camera coordinates is ``(0, cos p, sin p)``; a ray
  ``z * (a, b, 1)`` hits the ground plane ``h`` metres below the camera at
  ``z = h / (b cos p + sin p)``, which is ``f h / (v - v0)`` for ``p = 0``.

Where the intrinsics come from (:func:`camera_for_clip`): the clip's
``calibration.json`` when the source has one (SynthHDD writes it), else the HDD
default of :class:`DefaultCamera` (no intrinsics are published for HDD: 80 deg
horizontal FOV centre camera, principal point at the centre; the 1.5 m mount
height and zero pitch are assumptions, overridable per catalog).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from schemas import hdd_layout as HL

FAR_DEPTH_M = 1000.0  # depth written for sky / above-horizon pixels (fits float16)


class CameraError(ValueError):
    """Bad or missing camera calibration; the message names the file."""


@dataclass(frozen=True)
class DefaultCamera:
    """Camera assumed when a clip has no calibration file (HDD has none)."""

    hfov_deg: float = 80.0  # HDD centre camera (dataset paper)
    camera_height_m: float = 1.5  # assumption: roof/windshield mount of a sedan
    pitch_rad: float = 0.0  # assumption: optical axis level with the road


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3) valid for images of ``size`` = (W, H) px."""

    K: tuple[tuple[float, ...], ...]
    size: tuple[int, int]
    camera_height_m: float
    pitch_rad: float

    @property
    def k(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)  # (3, 3)

    @property
    def fx(self) -> float:
        return float(self.K[0][0])

    @property
    def fy(self) -> float:
        return float(self.K[1][1])

    @property
    def cx(self) -> float:
        return float(self.K[0][2])

    @property
    def cy(self) -> float:
        return float(self.K[1][2])

    def scaled(self, size: tuple[int, int]) -> "Camera":
        """The same camera for a map resized to ``size`` = (W, H)."""
        w, h = int(size[0]), int(size[1])
        sx, sy = w / self.size[0], h / self.size[1]
        k = self.k.copy()
        k[0, :] *= sx
        k[1, :] *= sy
        return Camera(K=_as_tuple(k), size=(w, h), camera_height_m=self.camera_height_m, pitch_rad=self.pitch_rad)

    # -- unprojection -------------------------------------------------------
    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Ray directions with unit z for pixel coords: (..., 3) = K^-1 [u v 1]."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        a = (u - self.cx) / self.fx
        b = (v - self.cy) / self.fy
        return np.stack([a, b, np.ones_like(a)], axis=-1)

    def unproject(self, u, v, depth) -> np.ndarray:
        """3D points (..., 3) in camera coords: depth * K^-1 [u v 1] (paper eq.).

        Non-finite depth gives non-finite points (callers mark them invalid).
        """
        with np.errstate(invalid="ignore"):
            return self.rays(u, v) * np.asarray(depth, dtype=np.float64)[..., None]

    # -- flat ground --------------------------------------------------------
    def ground_depth(self, v) -> np.ndarray:
        """Depth (m) of the ground plane seen at image row coordinate ``v``.

        Rows at or above the horizon get ``inf``.
        """
        b = (np.asarray(v, dtype=np.float64) - self.cy) / self.fy
        denom = b * math.cos(self.pitch_rad) + math.sin(self.pitch_rad)
        with np.errstate(divide="ignore"):
            z = np.where(denom > 1e-9, self.camera_height_m / np.maximum(denom, 1e-12), np.inf)
        return z

    @property
    def horizon_v(self) -> float:
        """Row coordinate of the horizon (where ground depth goes to infinity)."""
        return self.cy - self.fy * math.tan(self.pitch_rad)

    def ground_depth_map(self, far_m: float = FAR_DEPTH_M) -> np.ndarray:
        """(H, W) float32 depth of a flat world: ground below the horizon, ``far_m`` above.

        ``far_m`` may be ``inf`` (the fit mask uses that to find ground pixels).
        """
        w, h = self.size
        rows = np.arange(h, dtype=np.float64)
        z = np.minimum(self.ground_depth(rows), far_m).astype(np.float32)  # (H,)
        return np.repeat(z[:, None], w, axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "K": [list(r) for r in self.K],
            "width": self.size[0],
            "height": self.size[1],
            "camera_height_m": self.camera_height_m,
            "pitch_rad": self.pitch_rad,
        }


def _as_tuple(k: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(k, dtype=np.float64))


def default_camera(size: tuple[int, int], default: DefaultCamera = DefaultCamera()) -> Camera:
    """Camera with the given horizontal FOV, principal point at the centre, square pixels."""
    w, h = int(size[0]), int(size[1])
    f = (w / 2.0) / math.tan(math.radians(default.hfov_deg) / 2.0)
    k = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K=_as_tuple(k), size=(w, h), camera_height_m=default.camera_height_m, pitch_rad=default.pitch_rad)


def camera_from_dict(d: Mapping[str, Any], where: str = "calibration") -> Camera:
    """Camera from a calibration mapping (keys K, width, height, camera_height_m, pitch_rad)."""
    missing = [k for k in (HL.CALIBRATION_K, HL.CALIBRATION_WIDTH, HL.CALIBRATION_HEIGHT) if k not in d]
    if missing:
        raise CameraError(f"{where}: missing key(s) {missing}; expected K (3x3), width, height, "
                          f"camera_height_m, pitch_rad")
    k = np.asarray(d[HL.CALIBRATION_K], dtype=np.float64)
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise CameraError(f"{where}: K must be a finite 3x3 matrix with positive focal lengths, got {d[HL.CALIBRATION_K]!r}")
    w, h = int(d[HL.CALIBRATION_WIDTH]), int(d[HL.CALIBRATION_HEIGHT])
    if w <= 0 or h <= 0:
        raise CameraError(f"{where}: width/height must be positive, got {w}x{h}")
    return Camera(
        K=_as_tuple(k),
        size=(w, h),
        camera_height_m=float(d.get("camera_height_m", DefaultCamera.camera_height_m)),
        pitch_rad=float(d.get("pitch_rad", DefaultCamera.pitch_rad)),
    )


def load_calibration(path: str) -> Camera:
    """Camera from a ``calibration.json`` file."""
    try:
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
    except FileNotFoundError:
        raise CameraError(f"calibration file {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise CameraError(f"calibration file {path} is not valid JSON: {exc}") from None
    if not isinstance(d, dict):
        raise CameraError(f"calibration file {path}: expected a JSON object, got {type(d).__name__}")
    return camera_from_dict(d, where=f"calibration file {path}")


def camera_for_clip(calibration: str | None, source_size: tuple[int, int],
                    default: DefaultCamera = DefaultCamera()) -> Camera:
    """The clip's camera at source size: its calibration file if any, else the default."""
    path = calibration
    if path:
        cam = load_calibration(str(path))
        if tuple(cam.size) != tuple(int(x) for x in source_size):
            # calibrated at another resolution (e.g. a resized copy of the video)
            cam = cam.scaled(source_size)
        return cam
    return default_camera(source_size, default)
