"""`unproject` on hand-built artifacts with exactly known geometry, through the real store.

The scene (maps 160x90, boxes in 320x180 perception px, default 80 deg camera 1.5 m high):
flat road below the horizon with its exact ground-plane depth, a lane-marking stripe
under the ego, a car rectangle standing on the road at the depth of its bottom row, and
a pedestrian whose box centre falls between its legs (on the road behind).
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from pipeline.stage import Clip, StageContext
from pipeline.store import Store
from schemas import depth as DP
from schemas import segmentation as SG
from schemas import tracks as TK
from schemas import unproject as UP
from schemas.labelspace import LABEL_INDEX, STUFF_CLASSES, THING_INDEX
from stages import unproject as unproject_stage
from stages.perception.camera import default_camera

W, H = 160, 90  # map size
PW, PH = 320, 180  # perception size (boxes)
N_FRAMES = 3
CAR = (100, 50, 130, 70)  # map px
PERSON = (30, 50, 40, 75)
PERSON_DEPTH = 4.0


def commit(store, stage, fill, clip_id="clip_000000"):
    writer = store.writer(stage, clip_id, f"fp-{stage}", "1")
    fill(writer)
    files, arrays = writer.describe()
    writer.commit({"files": files, "arrays": arrays, "attrs": True})
    return store.reader(stage, clip_id, f"fp-{stage}")


def run_stage(store, module, inputs, params, clip_id="clip_000000", backend=None):
    writer = store.writer(module.STAGE.name, clip_id, f"fp-{module.STAGE.name}", "1")
    clip = Clip(clip_id=clip_id, session="s", source="test", split="train", identity="x", meta={})
    ctx = StageContext(stage=module.STAGE.name, fingerprint="fp", params=params, backend=backend, device="cpu",
                       inputs=inputs, out=writer, scratch="/tmp", clip=clip, show_progress=False)
    summary = module.STAGE.run(ctx)
    files, arrays = writer.describe()
    writer.commit({"files": files, "arrays": arrays, "attrs": True})
    return store.reader(module.STAGE.name, clip_id, f"fp-{module.STAGE.name}"), summary


def scene():
    """labels (H, W) uint8, metric depth (H, W) float32, camera at map size."""
    cam = default_camera((W, H))
    depth = cam.ground_depth_map(far_m=1000.0)
    labels = np.full((H, W), LABEL_INDEX["sky"], np.uint8)
    labels[int(np.ceil(cam.cy)) + 1:] = LABEL_INDEX["road"]
    labels[60:, 78:83] = LABEL_INDEX["lane marking"]
    x1, y1, x2, y2 = CAR
    labels[y1:y2 + 1, x1:x2 + 1] = LABEL_INDEX["car"]
    depth[y1:y2 + 1, x1:x2 + 1] = depth[y2, x1]  # the car stands where its box bottom touches the road
    x1, y1, x2, y2 = PERSON
    for legs in (np.s_[y1:y2 + 1, x1:x1 + 3], np.s_[y1:y2 + 1, x2 - 2:x2 + 1], np.s_[y1:y1 + 12, x1:x2 + 1]):
        labels[legs] = LABEL_INDEX["person"]
        depth[legs] = PERSON_DEPTH
    return labels, depth, cam


def tracks_table(rows):
    cols = {c: [] for c in TK.TRACKS_SCHEMA.names}
    for frame, tid, cls, score, box in rows:
        vals = dict(zip(TK.TRACKS_SCHEMA.names, [frame, tid, cls, THING_INDEX[cls], score,
                                                 *box, -1, True, 0, 0, tid]))
        for c in cols:
            cols[c].append(vals[c])
    return pa.table(cols, schema=TK.TRACKS_SCHEMA)


def to_perception(box):
    return [b * PW / W if i % 2 == 0 else b * PH / H for i, b in enumerate(box)]


@pytest.fixture
def artifacts(tmp_path):
    store = Store(str(tmp_path / "store"))
    labels, depth, cam = scene()

    def fill_seg(w):
        w.write_array(SG.LABEL_MAP, np.repeat(labels[None], N_FRAMES, 0), chunks=(20, H, W))
        w.set_attrs(**{SG.ATTR_SIZE: [W, H], SG.ATTR_PERCEPTION_SIZE: [PW, PH]})

    def fill_depth(kind, scale=1.0):
        def fill(w):
            d = depth if kind == DP.KIND_METRIC else scale / depth
            w.write_array(DP.DEPTH, np.repeat(d[None], N_FRAMES, 0).astype(np.float16), chunks=(20, H, W))
            w.set_attrs(**{DP.ATTR_KIND: kind, DP.ATTR_QUANTITY: DP.QUANTITY_DEPTH if kind == DP.KIND_METRIC
                           else DP.QUANTITY_INVERSE_DEPTH, DP.ATTR_SIZE: [W, H], DP.ATTR_PERCEPTION_SIZE: [PW, PH],
                           DP.ATTR_BACKEND: "test", DP.ATTR_CAMERA: cam.to_dict()})
        return fill

    rows = [(0, 7, "car", 0.9, to_perception(CAR)), (0, 8, "person", 0.8, to_perception(PERSON)),
            (2, 7, "car", 0.95, to_perception(CAR))]  # frame 1 has no detections

    def fill_tracks(w):
        w.write_table(TK.TRACKS_TABLE, tracks_table(rows), schema=TK.TRACKS_SCHEMA)
        w.set_attrs(**{TK.ATTR_PERCEPTION_SIZE: [PW, PH], TK.ATTR_NUM_FRAMES: N_FRAMES})

    return {
        "store": store, "labels": labels, "depth": depth, "cam": cam,
        "segmentation": commit(store, "segmentation", fill_seg),
        "metric": commit(store, "depth", fill_depth(DP.KIND_METRIC)),
        "relative": commit(store, "depth_rel", fill_depth(DP.KIND_RELATIVE, scale=37.0)),
        "tracks": commit(store, "tracks", fill_tracks),
    }


def run_unproject(a, depth_key="metric", **params):
    inputs = {"tracks": a["tracks"], "depth": a[depth_key], "segmentation": a["segmentation"]}
    clip_id = f"clip_{depth_key}_" + "_".join(f"{k}-{v}" for k, v in sorted(params.items()))
    return run_stage(a["store"], unproject_stage, inputs, unproject_stage.UnprojectParams(**params), clip_id=clip_id)


def things_by_track(reader, frame=0):
    df = reader.table(UP.THINGS_TABLE).to_pandas()
    return df[df[UP.COL_FRAME] == frame].set_index(UP.COL_TRACK_ID)


def test_box_centre_unprojected_with_its_depth_paper_mode(artifacts):
    reader, summary = run_unproject(artifacts, position="center")
    cam, depth = artifacts["cam"], artifacts["depth"]
    things = things_by_track(reader)
    u, v = (CAR[0] + CAR[2]) / 2, (CAR[1] + CAR[3]) / 2
    z_car = float(depth[CAR[3], CAR[0]])
    want = cam.unproject(np.array(u), np.array(v), np.array(z_car))
    np.testing.assert_allclose(things.loc[7, list(UP.POS_COLUMNS)].to_numpy(float), want, rtol=2e-3)
    # u, v are reported in perception px
    assert things.loc[7, UP.COL_U] == pytest.approx(u * PW / W)
    # the pedestrian's centre pixel is the road between its legs: the paper's choice sees the road
    assert things.loc[8, UP.COL_DEPTH] == pytest.approx(depth[int(round((PERSON[1] + PERSON[3]) / 2)), 35], rel=2e-3)
    assert summary["things"] == 3 and summary["valid_things"] == 3 and summary["position"] == "center"
    # the ego is the unprojected middle-bottom pixel: on the road, 1.5 m below the camera
    ego = np.asarray(reader.array(UP.EGO_POS)[0])
    np.testing.assert_allclose(ego, cam.unproject(np.array(80.0), np.array(89.0), np.array(depth[89, 80])),
                               rtol=2e-3)
    assert ego[1] == pytest.approx(1.5, rel=2e-3)


def test_median_mode_uses_the_objects_own_pixels(artifacts):
    reader, _ = run_unproject(artifacts, position="median")
    things = things_by_track(reader)
    assert things.loc[8, UP.COL_DEPTH] == pytest.approx(PERSON_DEPTH, rel=1e-3)
    assert things.loc[7, UP.COL_DEPTH] == pytest.approx(float(artifacts["depth"][CAR[3], CAR[0]]), rel=2e-3)


def test_relative_depth_is_normalised_at_the_ego_pixel(artifacts):
    metric, _ = run_unproject(artifacts, "metric", position="center")
    relative, summary = run_unproject(artifacts, "relative", position="center")
    assert relative.attrs()[UP.ATTR_DEPTH_KIND] == DP.KIND_RELATIVE
    z_ego = float(artifacts["depth"][89, 80])
    # inverse depth 37/z, no shift: relative positions are the metric ones times one common
    # factor, the inverse of the depth of the small patch at the ego pixel (rows 87..89)
    m, r = things_by_track(metric), things_by_track(relative)
    ratio = r[list(UP.POS_COLUMNS)].to_numpy(float) / m[list(UP.POS_COLUMNS)].to_numpy(float)
    np.testing.assert_allclose(ratio, ratio.mean(), rtol=5e-3)
    assert ratio.mean() == pytest.approx(1.0 / z_ego, rel=0.03)
    assert np.asarray(relative.array(UP.EGO_POS)[0])[2] == pytest.approx(1.0, rel=0.03)
    assert summary["depth_kind"] == DP.KIND_RELATIVE


def slow_stuff_reference(labels, depth, cam, ego, threshold=0.1, cells=28):
    """Per Stuff class: loop over cells, mean 3D point of the class pixels of owned cells."""
    h, w = labels.shape
    out = {}
    for name in STUFF_CLASSES:
        best, mask = np.inf, np.zeros((cells, cells), np.uint8)
        for r in range(cells):
            for c in range(cells):
                rows = [y for y in range(h) if (y * cells) // h == r]
                cols = [x for x in range(w) if (x * cells) // w == c]
                sub = labels[np.ix_(rows, cols)] == LABEL_INDEX[name]
                if sub.mean() < threshold:
                    continue
                mask[r, c] = 1
                ys, xs = np.nonzero(sub)
                pts = cam.unproject(np.array(cols)[xs].astype(float), np.array(rows)[ys].astype(float),
                                    depth[np.array(rows)[ys], np.array(cols)[xs]])
                best = min(best, float(np.linalg.norm(pts.mean(0) - ego)))
        out[name] = (mask, best)
    return out


def test_stuff_masks_and_min_distance_match_a_slow_reference(artifacts):
    reader, summary = run_unproject(artifacts)
    labels, cam = artifacts["labels"], artifacts["cam"]
    depth = artifacts["depth"].astype(np.float16).astype(np.float32)  # what the artifact holds
    ego = np.asarray(reader.array(UP.EGO_POS)[0], dtype=np.float64)
    ref = slow_stuff_reference(labels, depth, cam, ego)
    masks = np.asarray(reader.array(UP.STUFF_MASK)[0])
    dist = np.asarray(reader.array(UP.STUFF_DIST)[0])
    present = np.asarray(reader.array(UP.STUFF_PRESENT)[0])
    for s, name in enumerate(STUFF_CLASSES):
        want_mask, want_dist = ref[name]
        np.testing.assert_array_equal(masks[s], want_mask, err_msg=name)
        assert present[s] == want_mask.any()
        if np.isinf(want_dist):
            assert np.isinf(dist[s])
        else:
            assert dist[s] == pytest.approx(want_dist, rel=1e-4, abs=1e-4)
    road, marking = STUFF_CLASSES.index("road"), STUFF_CLASSES.index("lane marking")
    assert present[road] and present[marking] and not present[STUFF_CLASSES.index("traffic light")]
    assert dist[marking] < 1.0  # the stripe runs under the ego
    assert summary["stuff_present_fraction"]["road"] == 1.0


def test_frames_without_detections_and_empty_tracks(artifacts):
    reader, _ = run_unproject(artifacts)
    df = reader.table(UP.THINGS_TABLE).to_pandas()
    assert sorted(df[UP.COL_FRAME].unique()) == [0, 2]
    assert reader.array(UP.EGO_POS).shape == (N_FRAMES, 3)

    store = artifacts["store"]
    empty = commit(store, "tracks_empty", lambda w: w.write_table(TK.TRACKS_TABLE, tracks_table([]),
                                                                  schema=TK.TRACKS_SCHEMA))
    inputs = {"tracks": empty, "depth": artifacts["metric"], "segmentation": artifacts["segmentation"]}
    r2, summary = run_stage(store, unproject_stage, inputs, unproject_stage.UnprojectParams(), clip_id="clip_empty")
    assert r2.table(UP.THINGS_TABLE).num_rows == 0 and summary["things"] == 0
    assert r2.array(UP.STUFF_DIST).shape == (N_FRAMES, len(STUFF_CLASSES))


def test_bad_params_and_inconsistent_tracks_are_clear_errors(artifacts):
    with pytest.raises(ValueError, match="position"):
        run_unproject(artifacts, position="centroid")
    store = artifacts["store"]
    bad = commit(store, "tracks_bad", lambda w: w.write_table(
        TK.TRACKS_TABLE, tracks_table([(5, 1, "car", 0.5, to_perception(CAR))]), schema=TK.TRACKS_SCHEMA))
    inputs = {"tracks": bad, "depth": artifacts["metric"], "segmentation": artifacts["segmentation"]}
    with pytest.raises(ValueError, match="clip_bad.*frames 5"):
        run_stage(store, unproject_stage, inputs, unproject_stage.UnprojectParams(), clip_id="clip_bad")


def test_the_in_memory_core_unprojects_one_frame_from_arrays():
    """unproject_frame without a store: a wall at 10 m with a road strip, one box, labels at half size."""
    camera = default_camera((W, H))
    dmap = np.full((H, W), 10.0, np.float32)
    dmap[70:75, 100:110] = 4.0  # the box's centre pixel (105, 72) sees 4 m
    labels = np.zeros((H // 2, W // 2), np.uint8)
    labels[40:, :] = LABEL_INDEX["road"]  # rows 80.. at map size: the ego pixel's row is on the road
    grid = unproject_stage.StuffGrid((W, H))
    one = unproject_stage.unproject_frame(dmap, labels, np.array([[100.0, 60.0, 110.0, 84.0]]), np.array(["car"]),
                                          camera, grid, DP.QUANTITY_DEPTH, "center",
                                          unproject_stage.UnprojectParams())
    f, cx, cy = W / 2 / np.tan(np.radians(40)), W / 2, H / 2  # 80 deg HFOV, principal point at the centre
    assert one.u.tolist() == [105.0] and one.v.tolist() == [72.0] and one.z.tolist() == [4.0]
    np.testing.assert_allclose(one.xyz[0], [4.0 * (105 - cx) / f, 4.0 * (72 - cy) / f, 4.0], rtol=1e-6)
    # the ego is the middle-bottom pixel at 10 m
    np.testing.assert_allclose(one.ego, [10.0 * (W // 2 - cx) / f, 10.0 * (H - 1 - cy) / f, 10.0], rtol=1e-6)
    road = STUFF_CLASSES.index("road")
    assert one.stuff_present.tolist() == [int(i == road) for i in range(len(STUFF_CLASSES))]
    assert one.stuff_mask[road].sum() > 0 and np.isfinite(one.stuff_dist[road])
    assert np.isinf(np.delete(one.stuff_dist, road)).all()
    empty = unproject_stage.unproject_frame(dmap, labels, np.zeros((0, 4)), np.array([], str), camera, grid,
                                            DP.QUANTITY_DEPTH, "center", unproject_stage.UnprojectParams())
    assert empty.xyz.shape == (0, 3) and np.array_equal(empty.ego, one.ego)
