"""Geometry of the renderer: road-plane depth, and truth maps against boxes."""
from __future__ import annotations

import math
import os

import numpy as np
import pandas as pd
import pytest

from schemas import synth as SY
from schemas.labelspace import LABEL_INDEX, THING_CLASSES
from schemas.synth import SKY_DEPTH_M
from stages.synth import camera as C
from stages.synth import render as R
from stages.synth.truth import SessionTruth


def test_road_plane_depth_matches_pinhole_formula():
    # level camera (no pitch, no roll) over the flat ground: depth at row v is f*h/(v - v0)
    w, h_px, h = 320, 180, 1.45
    K = C.intrinsics(w, h_px, 80.0)
    pose = C.Pose(np.array([5.75, -60.0, h]), C.rotation_world_to_cam(math.pi / 2, 0.0, 0.0))
    out = R.render(K, (w, h_px), pose, R.BoxSet.concat([]), np.zeros((1, 3), np.uint8), truth=True)
    depth, sem = out["depth"], out["semantic"]
    f, v0 = K[1, 1], K[1, 2]
    rows = np.arange(int(v0) + 3, h_px)
    expect = f * h / (rows - v0)
    got = depth[rows, w // 2]
    np.testing.assert_allclose(got, expect, rtol=1e-3)
    # rows above the horizon are sky with the sky depth
    assert np.all(sem[: int(v0) - 1] == LABEL_INDEX["sky"])
    assert np.all(depth[: int(v0) - 1] == SKY_DEPTH_M)


def test_pitch_moves_the_horizon_down():
    w, h_px = 320, 180
    K = C.intrinsics(w, h_px, 80.0)
    pitch = 0.05
    pose = C.Pose(np.array([5.75, -60.0, 1.45]), C.rotation_world_to_cam(math.pi / 2, pitch, 0.0))
    sem = R.render(K, (w, h_px), pose, R.BoxSet.concat([]), np.zeros((1, 3), np.uint8), truth=True)["semantic"]
    horizon = K[1, 2] - K[1, 1] * math.tan(pitch)   # a downward pitch lifts the horizon in the image
    col = sem[:, w // 2]
    first_ground = int(np.argmax(col != LABEL_INDEX["sky"]))
    assert abs(first_ground - horizon) <= 1.5


def _truth(root):
    gt = os.path.join(root, "ground_truth")
    return [SessionTruth.load(os.path.join(gt, s)) for s in sorted(os.listdir(gt))]


def test_projected_3d_boxes_agree_with_2d_boxes_and_instance_masks(tiny_release):
    checked = 0
    for truth in _truth(tiny_release):
        cam = truth.camera
        K = cam["K"]
        for f in range(0, truth.n_frames, 37):
            boxes = truth.boxes(f)
            maps = truth.render(f, (cam["width"], cam["height"]))
            inst = maps["instance"]
            agents = truth.agents(f).set_index("instance_id")
            for b in boxes.itertuples(index=False):
                # 3D centre in camera coords projects inside the 2D box
                if b.truncation == 0 and b.z > 1.0:
                    u = K[0, 0] * b.x / b.z + K[0, 2]
                    v = K[1, 1] * b.y / b.z + K[1, 2]
                    assert b.x1 - 1 <= u <= b.x2 + 1 and b.y1 - 1 <= v <= b.y2 + 1
                    assert abs(agents.loc[b.instance_id, "cam_z"] - b.depth_m) < 1e-3
                ys, xs = np.nonzero(inst == b.instance_id)
                assert len(xs) > 0, "a listed box must have visible pixels"
                # every visible pixel lies inside the 2D box
                assert xs.min() >= b.x1 - 1.5 and xs.max() <= b.x2 + 1.5
                assert ys.min() >= b.y1 - 1.5 and ys.max() <= b.y2 + 1.5
                if b.visible_fraction > 0.98 and b.truncation == 0 and (b.x2 - b.x1) > 8:
                    mb = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
                    inter = max(0, min(mb[2], b.x2) - max(mb[0], b.x1)) * max(0, min(mb[3], b.y2) - max(mb[1], b.y1))
                    union = (mb[2] - mb[0]) * (mb[3] - mb[1]) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter
                    assert inter / union > 0.6
                checked += 1
    assert checked > 20


def test_semantic_and_depth_agree_with_instances(tiny_release):
    thing_labels = {LABEL_INDEX[c] for c in THING_CLASSES}
    for truth in _truth(tiny_release)[:2]:
        cam = truth.camera
        for f in range(5, truth.n_frames, 53):
            m = truth.render(f, (cam["width"], cam["height"]))
            inst, sem, depth = m["instance"], m["semantic"], m["depth"]
            on = inst > 0
            assert set(np.unique(sem[on]).tolist()) <= thing_labels
            assert np.all(depth[on] < 200.0) and np.all(depth[on] > 0.1)
            boxes = truth.boxes(f).set_index("instance_id")
            agents = truth.agents(f).set_index("instance_id")
            for iid in np.unique(inst[on]):
                # the object's pixels are as far as its 3D centre, up to its half diagonal
                d = np.median(depth[inst == iid])
                a = agents.loc[iid]
                assert abs(d - boxes.loc[iid, "depth_m"]) <= 0.5 * np.hypot(a.length, a.width) + 0.5
            # sky only at the sky depth, never on things
            assert np.all(depth[sem == LABEL_INDEX["sky"]] == SKY_DEPTH_M)


# int64 ids, class as pandas types a column of strings ("str" under pandas 3, "object" before), float32 rest
BOX_DTYPES = {SY.COL_INSTANCE_ID: "int64", SY.COL_CLASS: str(pd.Series(["car"]).dtype),
              **{c: "float32" for c in SY.BOX_COLUMNS[2:]}}


def test_boxes_of_a_frame_with_nothing_visible_have_the_same_column_types(tiny_release):
    # an empty frame used to come back as float64 columns, which a concat with the other frames
    # then re-typed by whatever pandas does with empty frames
    empty = full = 0
    for truth in _truth(tiny_release):
        for f in range(0, truth.n_frames, 7):
            boxes = truth.boxes(f)
            assert {c: str(t) for c, t in boxes.dtypes.items()} == BOX_DTYPES, (truth.directory, f)
            empty += len(boxes) == 0
            full += len(boxes) > 0
    assert empty and full


def test_render_at_other_size_scales(tiny_release):
    truth = _truth(tiny_release)[0]
    big = truth.render(30, (320, 180))
    small = truth.render(30, (160, 90))
    assert small["semantic"].shape == (90, 160) and small["depth"].dtype == np.float32
    # the same objects are present
    a = set(np.unique(big["instance"]).tolist())
    b = set(np.unique(small["instance"]).tolist())
    assert b <= a and len(b) >= len(a) - 3


def test_bad_frame_is_a_clear_error(tiny_release):
    truth = _truth(tiny_release)[0]
    with pytest.raises(ValueError, match="outside"):
        truth.boxes(10 ** 6)
