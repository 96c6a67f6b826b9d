"""Camera: intrinsics, unprojection and flat-ground depth against hand-computed values."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stages.perception import camera as cam


def test_default_camera_has_80_degree_fov_and_centred_principal_point():
    c = cam.default_camera((1280, 720))
    # f = (W/2) / tan(40 deg) = 640 / 0.83910 = 762.72
    assert c.fx == pytest.approx(762.72, abs=0.01)
    assert c.fy == c.fx
    assert (c.cx, c.cy) == (640.0, 360.0)
    # the image edge column is 40 degrees off axis
    ray = c.rays(np.array(1280.0), np.array(360.0))
    assert math.degrees(math.atan2(ray[0], ray[2])) == pytest.approx(40.0)


def test_ground_depth_level_camera_is_f_h_over_v_minus_v0():
    c = cam.Camera(K=((500.0, 0, 320.0), (0, 500.0, 180.0), (0, 0, 1)), size=(640, 360),
                   camera_height_m=1.5, pitch_rad=0.0)
    # hand computed: row 330 -> 500 * 1.5 / 150 = 5.0 m; row 280 -> 7.5 m; row 190 -> 75 m
    np.testing.assert_allclose(c.ground_depth(np.array([330.0, 280.0, 190.0])), [5.0, 7.5, 75.0])
    assert np.isinf(c.ground_depth(np.array(180.0)))  # horizon
    assert np.isinf(c.ground_depth(np.array(100.0)))  # sky
    dmap = c.ground_depth_map(far_m=1000.0)
    assert dmap.shape == (360, 640) and dmap.dtype == np.float32
    assert dmap[330, 17] == pytest.approx(5.0)
    assert dmap[100, 0] == 1000.0


def test_ground_depth_with_pitch_matches_ray_plane_intersection():
    pitch = math.radians(5.0)
    c = cam.Camera(K=((500.0, 0, 320.0), (0, 500.0, 180.0), (0, 0, 1)), size=(640, 360),
                   camera_height_m=1.6, pitch_rad=pitch)
    # horizon moves up by f tan(pitch) = 43.74 px
    assert c.horizon_v == pytest.approx(180.0 - 500.0 * math.tan(pitch))
    v = 300.0
    z = float(c.ground_depth(np.array(v)))
    # hand computed: the ray's angle below horizontal is pitch + atan((v - cy) / f);
    # the ground point is at horizontal distance d = h / tan(angle); its camera z is
    # d cos(pitch) + h sin(pitch)
    angle = pitch + math.atan((v - 180.0) / 500.0)
    d = 1.6 / math.tan(angle)
    assert z == pytest.approx(d * math.cos(pitch) + 1.6 * math.sin(pitch), rel=1e-9)
    # and the unprojected point lies 1.6 m below the camera along world "down"
    p = c.unproject(np.array(100.0), np.array(v), np.array(z))
    down = np.array([0.0, math.cos(pitch), math.sin(pitch)])
    assert float(p @ down) == pytest.approx(1.6)


def test_unproject_inverts_projection_and_scaling_keeps_geometry():
    c = cam.default_camera((640, 360))
    pts = np.array([[2.0, 1.0, 10.0], [-3.0, 0.5, 25.0]])
    u = c.fx * pts[:, 0] / pts[:, 2] + c.cx
    v = c.fy * pts[:, 1] / pts[:, 2] + c.cy
    np.testing.assert_allclose(c.unproject(u, v, pts[:, 2]), pts)
    half = c.scaled((320, 180))
    np.testing.assert_allclose(half.unproject(u / 2, v / 2, pts[:, 2]), pts)


def test_calibration_file_is_read_and_rescaled(tmp_path):
    k = [[900.0, 0, 640.0], [0, 900.0, 360.0], [0, 0, 1]]
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"K": k, "width": 1280, "height": 720, "camera_height_m": 1.4, "pitch_rad": 0.02}))
    c = cam.camera_for_clip(str(path), (640, 360))
    assert c.size == (640, 360) and c.fx == 450.0 and c.cx == 320.0
    assert (c.camera_height_m, c.pitch_rad) == (1.4, 0.02)
    # no calibration: HDD default, overridable
    d = cam.camera_for_clip(None, (640, 360), cam.DefaultCamera(hfov_deg=90.0, camera_height_m=1.2))
    assert d.fx == pytest.approx(320.0) and d.camera_height_m == 1.2


def test_bad_calibration_names_the_file(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"K": [[1, 0], [0, 1]], "width": 10, "height": 10}))
    with pytest.raises(cam.CameraError, match="calibration.json.*3x3"):
        cam.load_calibration(str(path))
    with pytest.raises(cam.CameraError, match="does not exist"):
        cam.load_calibration(str(tmp_path / "missing.json"))
