"""Constant-velocity Kalman filter on the box state used by Deep SORT.

State (8,): x, y (box center, px), a (aspect w/h), h (height, px) and their
velocities per tracking step.  Measurement (4,): x, y, a, h.  As in Wojke et
al., every noise standard deviation except the aspect's is proportional to the
box height, so a near (tall) box may move more pixels than a far one.

One step = one tracking frame (the sampled 3 fps by default; see
tracker.rate_defaults for other rates).  Deep SORT's weights (1/20 position,
1/160 velocity) were tuned at 25-30 fps; at 3 fps a step is ten video frames,
so the process noise per step is larger (see `KalmanParams`).  The
measurement noise describes the detector's box error, which does not depend on
the frame rate, and keeps the original weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# 0.95 quantile of the chi-square distribution with N degrees of freedom
# (Deep SORT's gating thresholds, N = 1..9).
CHI2INV95 = {1: 3.8415, 2: 5.9915, 3: 7.8147, 4: 9.4877, 5: 11.070, 6: 12.592, 7: 14.067, 8: 15.507, 9: 16.919}


@dataclass(frozen=True)
class KalmanParams:
    # Process noise per step, relative to box height.  Deep SORT's 30 fps values
    # are 1/20 and 1/160.  A step here is 10 video frames; a white-acceleration
    # model would scale both by 10**1.5 ~ 32, which opens the gate to everything.
    # Picked on SynthHDD at 3 fps (2 sessions, TrackEval; see the report):
    # 0.2 (4x) and 0.1 (16x) gave IDF1 0.62 / 0.60 against 0.48 / 0.29 with the
    # 30 fps values; 0.3 / 0.15 and 0.2 / 0.2 were no better.  The velocity
    # weight grows most because ego-motion changes box velocities a lot in 1/3 s.
    std_weight_position: float = 0.2
    std_weight_velocity: float = 0.1
    # Detector box noise relative to height (frame-rate independent: Deep SORT's).
    std_weight_measurement: float = 1.0 / 20


class KalmanFilter:
    """Deep SORT's filter: ``initiate``, ``predict``, ``project``, ``update``, ``gating_distance``."""

    ndim = 4

    def __init__(self, params: KalmanParams = KalmanParams(), dt: float = 1.0) -> None:
        self.params = params
        self._motion = np.eye(2 * self.ndim)  # (8, 8) F
        for i in range(self.ndim):
            self._motion[i, self.ndim + i] = dt
        self._update = np.eye(self.ndim, 2 * self.ndim)  # (4, 8) H

    def initiate(self, measurement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """New track from an unassociated measurement (x, y, a, h): mean (8,), cov (8, 8).

        Velocities start at zero with a wide prior (10x the per-step weight).
        """
        measurement = np.asarray(measurement, dtype=float)
        mean = np.r_[measurement, np.zeros(self.ndim)]
        h = measurement[3]
        wp, wv = self.params.std_weight_position, self.params.std_weight_velocity
        std = np.array([2 * wp * h, 2 * wp * h, 1e-2, 2 * wp * h, 10 * wv * h, 10 * wv * h, 1e-5, 10 * wv * h])
        return mean, np.diag(np.square(std))

    def predict(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step ahead: mean (8,), cov (8, 8)."""
        h = mean[3]
        wp, wv = self.params.std_weight_position, self.params.std_weight_velocity
        std = np.array([wp * h, wp * h, 1e-2, wp * h, wv * h, wv * h, 1e-5, wv * h])
        q = np.diag(np.square(std))
        mean = self._motion @ mean
        cov = self._motion @ cov @ self._motion.T + q
        return mean, cov

    def project(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State distribution -> measurement space: mean (4,), cov (4, 4)."""
        h = mean[3]
        wm = self.params.std_weight_measurement
        r = np.diag(np.square([wm * h, wm * h, 1e-1, wm * h]))
        return self._update @ mean, self._update @ cov @ self._update.T + r

    def update(self, mean: np.ndarray, cov: np.ndarray, measurement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Correct with a measurement (x, y, a, h): mean (8,), cov (8, 8)."""
        proj_mean, proj_cov = self.project(mean, cov)
        # K = P H^T S^-1, solved rather than inverted: (8, 4).  np.linalg.solve, not
        # scipy's triangular solvers: those dispatch to threaded BLAS and cost ~20x
        # more on a 4x4 system under load.
        gain = np.linalg.solve(proj_cov, (cov @ self._update.T).T).T
        innovation = np.asarray(measurement, dtype=float) - proj_mean
        new_mean = mean + gain @ innovation
        new_cov = cov - gain @ proj_cov @ gain.T
        return new_mean, new_cov

    def gating_distance(
        self, mean: np.ndarray, cov: np.ndarray, measurements: np.ndarray, only_position: bool = False
    ) -> np.ndarray:
        """Squared Mahalanobis distance (N,) of measurements (N, 4) to the projected state.

        Compare with CHI2INV95[4] (or [2] with ``only_position``: x, y only).
        """
        proj_mean, proj_cov = self.project(mean, cov)
        measurements = np.asarray(measurements, dtype=float).reshape(-1, self.ndim)
        if only_position:
            proj_mean, proj_cov, measurements = proj_mean[:2], proj_cov[:2, :2], measurements[:, :2]
        d = measurements - proj_mean  # (N, k)
        return np.einsum("nk,kn->n", d, np.linalg.solve(proj_cov, d.T))  # d^T S^-1 d per row


def xyxy_to_xyah(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N, 4) center x, center y, aspect w/h, height."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    w = boxes[:, 2] - boxes[:, 0]
    h = np.maximum(boxes[:, 3] - boxes[:, 1], 1e-6)
    return np.stack([boxes[:, 0] + w / 2, boxes[:, 1] + h / 2, w / h, h], axis=1)


def xyah_to_xyxy(xyah: np.ndarray) -> np.ndarray:
    """(N, 4) center x, center y, aspect, height -> (N, 4) xyxy."""
    xyah = np.asarray(xyah, dtype=float).reshape(-1, 4)
    w = xyah[:, 2] * xyah[:, 3]
    h = xyah[:, 3]
    return np.stack([xyah[:, 0] - w / 2, xyah[:, 1] - h / 2, xyah[:, 0] + w / 2, xyah[:, 1] + h / 2], axis=1)
