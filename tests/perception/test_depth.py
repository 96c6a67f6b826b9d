"""Depth backends: ground plane vs hand-computed values, the relative->metric fit, `hf` with a tiny DPT."""
from __future__ import annotations

import socket

import numpy as np
import pytest

from schemas import depth as DP
from stages.perception import depth as dep
from stages.perception.camera import Camera, default_camera


def level_camera():
    return Camera(K=((400.0, 0, 320.0), (0, 400.0, 180.0), (0, 0, 1)), size=(640, 360),
                  camera_height_m=1.5, pitch_rad=0.0)


def test_ground_plane_backend_rows_match_f_h_over_v_minus_v0():
    backend = dep.GroundPlaneDepth(level_camera(), far_m=500.0)
    maps = backend.predict(None, np.arange(3), np.arange(3))
    assert maps.shape == (3, 360, 640) and maps.dtype == np.float32
    assert (backend.kind, backend.quantity) == (DP.KIND_METRIC, DP.QUANTITY_DEPTH)
    # hand computed: 400 * 1.5 / (359 - 180) = 3.352 m, 400 * 1.5 / (240 - 180) = 10 m
    assert maps[0, 359, 5] == pytest.approx(600.0 / 179.0)
    assert maps[2, 240, 600] == pytest.approx(10.0)
    assert maps[1, 181, 0] == pytest.approx(500.0)  # 600 m > far_m: clamped
    assert (maps[:, :181] == 500.0).all()  # horizon and sky


def test_fit_recovers_scale_and_shift_despite_outliers():
    cam = level_camera()
    mask = dep.fit_mask(cam, dep.FitRegion())
    z = cam.ground_depth_map(np.inf)  # (H, W)
    s, t = 120.0, 0.7
    pred = (s / np.where(np.isfinite(z), z, 1e9) + t).astype(np.float32)
    # a car in the road region: pred says much nearer than the ground there
    pred[250:300, 300:340] *= 3.0
    a, b = dep.fit_inverse_depth(pred[mask], z[mask])
    # 1/z = (pred - t) / s  =>  a = 1/s, b = -t/s
    assert a == pytest.approx(1.0 / s, rel=1e-3)
    assert b == pytest.approx(-t / s, rel=1e-2, abs=1e-5)
    metric = dep.inverse_to_depth(pred, a, b, far_m=1000.0)
    road = mask.copy()
    road[250:300, 300:340] = False
    np.testing.assert_allclose(metric[road], z[road], rtol=1e-3)
    # sky: pred = t exactly -> inverse depth 0 -> far
    assert metric[0, 0] == 1000.0


def test_fit_fails_cleanly_on_degenerate_input():
    z = np.linspace(5, 40, 200)
    assert dep.fit_inverse_depth(np.full(200, 3.0), z) is None  # constant prediction
    assert dep.fit_inverse_depth(-1.0 / z, z) is None  # nearer = smaller: a <= 0
    assert dep.fit_inverse_depth(1.0 / z[:10], z[:10]) is None  # too few pixels


def test_fit_mask_is_bottom_centre_below_horizon():
    cam = default_camera((320, 180))
    mask = dep.fit_mask(cam, dep.FitRegion(bottom_fraction=0.4, center_fraction=0.5, max_depth_m=40.0))
    rows, cols = np.nonzero(mask)
    assert rows.min() >= 180 * 0.6 and cols.min() >= 320 * 0.25 - 1 and cols.max() <= 320 * 0.75
    assert (cam.ground_depth(rows.astype(float)) <= 40.0).all()


@pytest.fixture
def no_network(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args!r}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def tiny_dpt(path):
    import torch
    from transformers import DPTConfig, DPTForDepthEstimation, DPTImageProcessor

    torch.manual_seed(0)
    cfg = DPTConfig(hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32,
                    image_size=32, patch_size=8, backbone_out_indices=[0, 1, 2, 3],
                    neck_hidden_sizes=[8, 8, 8, 8], fusion_hidden_size=8, reassemble_factors=[4, 2, 1, 0.5])
    DPTForDepthEstimation(cfg).save_pretrained(path)
    DPTImageProcessor(size={"height": 32, "width": 32}).save_pretrained(path)


@pytest.mark.slow
def test_hf_dpt_loads_locally_relative_output_at_map_size(tmp_path, no_network):
    import torch

    torch.set_num_threads(1)
    tiny_dpt(tmp_path)
    cam = default_camera((96, 54))
    backend = dep.HFDepth(str(tmp_path), cam, calibrate=False, batch_size=2)
    assert (backend.kind, backend.quantity) == (DP.KIND_RELATIVE, DP.QUANTITY_INVERSE_DEPTH)
    rgb = np.random.default_rng(0).integers(0, 256, (3, 54, 96, 3), dtype=np.uint8)
    out = backend.predict(rgb, np.arange(3), np.arange(3))
    assert out.shape == (3, 54, 96) and out.dtype == np.float32 and np.isfinite(out).all()
    # equals the model's own prediction resized to the map
    from transformers import DPTForDepthEstimation, DPTImageProcessor

    model = DPTForDepthEstimation.from_pretrained(str(tmp_path), local_files_only=True).eval()
    proc = DPTImageProcessor.from_pretrained(str(tmp_path), local_files_only=True)
    with torch.inference_mode():
        pred = model(**proc(images=list(rgb), return_tensors="pt")).predicted_depth
    want = torch.nn.functional.interpolate(pred[:, None], size=(54, 96), mode="bilinear", align_corners=False)[:, 0]
    np.testing.assert_allclose(out, want.numpy(), rtol=1e-5, atol=1e-7)
    # calibrated: metric or a clear error naming the clip (a random model may not fit)
    calibrated = dep.HFDepth(str(tmp_path), cam, calibrate=True, clip_id="clipX")
    assert calibrated.kind == DP.KIND_METRIC
    try:
        metric = calibrated.predict(rgb, np.arange(3), np.arange(3))
    except dep.DepthFitError as exc:
        assert "clipX" in str(exc)
    else:
        assert metric.shape == (3, 54, 96) and (metric > 0).all()
