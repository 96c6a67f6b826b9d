"""Kalman filter and matching primitives of Deep SORT against hand-computed values.

With a diagonal initial covariance every coordinate (x, y, a, h) evolves as an
independent (position, velocity) pair, so the reference below is the scalar
Kalman recursion written out by hand.
"""
import numpy as np
import pytest

from stages.perception.deepsort import matching
from stages.perception.deepsort.kalman import (
    CHI2INV95,
    KalmanFilter,
    KalmanParams,
    xyah_to_xyxy,
    xyxy_to_xyah,
)

P = KalmanParams(std_weight_position=0.1, std_weight_velocity=1 / 16, std_weight_measurement=1 / 20)
Z0 = np.array([100.0, 50.0, 0.5, 40.0])  # x, y, a, h


def test_initiate_matches_hand_values():
    mean, cov = KalmanFilter(P).initiate(Z0)
    np.testing.assert_allclose(mean, [100, 50, 0.5, 40, 0, 0, 0, 0])
    # std: 2*0.1*40 = 8 for x, y, h; 1e-2 for a; 10*40/16 = 25 for the velocities, 1e-5 for va
    np.testing.assert_allclose(np.diag(cov), [64, 64, 1e-4, 64, 625, 625, 1e-10, 625])
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0


def test_predict_matches_hand_values():
    kf = KalmanFilter(P)
    mean, cov = kf.initiate(Z0)
    mean[4] = 3.0  # vx = 3 px/step
    mean, cov = kf.predict(mean, cov)
    assert mean[0] == pytest.approx(103.0)
    assert mean[1] == pytest.approx(50.0)
    # P'xx = Pxx + Pvv + Qxx = 64 + 625 + (0.1*40)^2 ; P'xv = Pvv ; P'vv = Pvv + (40/16)^2
    assert cov[0, 0] == pytest.approx(64 + 625 + 16)
    assert cov[0, 4] == pytest.approx(625)
    assert cov[4, 4] == pytest.approx(625 + 6.25)
    assert cov[0, 1] == 0.0


def test_update_matches_scalar_kalman():
    kf = KalmanFilter(P)
    mean, cov = kf.initiate(Z0)
    mean[4] = 3.0
    mean, cov = kf.predict(mean, cov)
    z = np.array([110.0, 50.0, 0.5, 40.0])
    new_mean, new_cov = kf.update(mean, cov, z)
    pxx, pxv, pvv = 705.0, 625.0, 631.25
    s = pxx + (40 / 20) ** 2  # innovation variance: + R = (h/20)^2
    innovation = 110.0 - 103.0
    assert new_mean[0] == pytest.approx(103.0 + pxx / s * innovation)
    assert new_mean[4] == pytest.approx(3.0 + pxv / s * innovation)
    assert new_cov[0, 0] == pytest.approx(pxx - pxx**2 / s)
    assert new_cov[0, 4] == pytest.approx(pxv - pxx * pxv / s)
    assert new_cov[4, 4] == pytest.approx(pvv - pxv**2 / s)
    assert new_mean[1] == pytest.approx(50.0)  # y untouched by a zero innovation


def test_gating_distance_and_gate():
    kf = KalmanFilter(P)
    mean, cov = kf.initiate(Z0)
    mean, cov = kf.predict(mean, cov)
    near = Z0 + [30, 0, 0, 0]
    far = Z0 + [90, 0, 0, 0]
    d = kf.gating_distance(mean, cov, np.stack([near, far]))
    s = 705 + 4.0  # projected x variance
    np.testing.assert_allclose(d, [30**2 / s, 90**2 / s])
    assert d[0] < CHI2INV95[4] < d[1]

    class T:  # the gate only reads mean and cov
        pass

    t = T()
    t.mean, t.cov = mean, cov
    cost = matching.gate_cost_matrix(kf, np.zeros((1, 2)), [t], np.stack([near, far]), [0], [0, 1])
    assert cost[0, 0] == 0.0 and cost[0, 1] == matching.GATED


def test_box_conversions_roundtrip():
    boxes = np.array([[10.0, 20.0, 50.0, 100.0], [0.0, 0.0, 1.0, 2.0]])
    xyah = xyxy_to_xyah(boxes)
    np.testing.assert_allclose(xyah[0], [30, 60, 0.5, 80])
    np.testing.assert_allclose(xyah_to_xyxy(xyah), boxes)


def test_iou_and_cosine():
    iou = matching.iou_xyxy(np.array([0, 0, 10, 10.0]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30.0]]))
    np.testing.assert_allclose(iou, [1.0, 50 / 150, 0.0])
    gallery = np.array([[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(matching.cosine_distance(gallery, np.array([[0.0, 1.0], [1.0, 1.0]])),
                               [0.0, 1 - np.sqrt(0.5)])


def test_min_cost_matching_rejects_above_threshold():
    cost = np.array([[0.1, 0.9], [0.8, 0.95]])
    fn = lambda t, d: cost[np.ix_(t, d)]  # noqa: E731
    matches, ut, ud = matching.min_cost_matching(fn, 0.5, [0, 1], [0, 1])
    assert matches == [(0, 0)] and ut == [1] and ud == [1]


def test_cascade_prefers_recently_seen_track():
    class T:
        def __init__(self, tsu):
            self.time_since_update = tsu

    tracks = [T(3), T(1)]  # track 0 lost for 3 steps, track 1 seen last step
    fn = lambda t, d: np.full((len(t), len(d)), 0.1)  # noqa: E731 - both equally good
    matches, unmatched, ud = matching.matching_cascade(fn, 0.2, 5, tracks, [0, 1], [0])
    assert matches == [(1, 0)] and unmatched == [0] and ud == []
