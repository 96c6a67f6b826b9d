"""The `tracks` stage end to end: frames + tracks through pipeline.api.Project (sync).

A real H.264 video of moving coloured boxes goes through the `videos` source,
the `frames` stage and `tracks` with the `torchvision` backend (a randomly
initialised ResNet-18 Mask R-CNN whose state dict is saved to tmp_path and
loaded by the real loading code).  The random detector says nothing about
tracking quality (the TrackEval tests do); this checks the artifact contract
the downstream stages code against.
"""
from __future__ import annotations

from fractions import Fraction

import os

import numpy as np
import pytest
import torch

from pipeline.api import Project
from schemas import frames as FR
from schemas import tracks as TK
from schemas.labelspace import THING_CLASSES
from stages.perception import detection as det

W, H, FPS, N = 320, 180, 30, 90  # 3 s of video -> 9 frames at 3 fps


def write_boxes_video(path):
    import av

    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=Fraction(FPS))
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"preset": "ultrafast"}
        for i in range(N):
            img = np.full((H, W, 3), 90, np.uint8)
            img[60:120, 20 + 2 * i : 80 + 2 * i] = (220, 40, 40)
            img[90:150, 250 - i : 290 - i] = (40, 40, 220)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


@pytest.fixture(scope="module")
def project_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tracks")
    (tmp / "videos").mkdir()
    write_boxes_video(tmp / "videos" / "drive.mp4")
    torch.manual_seed(0)
    model = det.build_maskrcnn(det.TorchvisionDetectorParams(backbone="resnet18", min_size=128, max_size=256))
    with torch.no_grad():  # the random classifier should favour a Thing class (COCO 3 = car)
        model.roi_heads.box_predictor.cls_score.bias[3] += 6.0
    torch.save(model.state_dict(), tmp / "maskrcnn_r18.pt")
    return tmp


def catalog(tmp, backend="torchvision", **params):
    tracks_params = {"backbone": "resnet18", "weights": str(tmp / "maskrcnn_r18.pt"), "min_size": 128,
                     "max_size": 256, "score_threshold": 0.0, "top_k": 4, "n_init": 1, **params}
    return {
        "store": str(tmp / "store"),
        "sources": {"cam": {"kind": "videos", "path": str(tmp / "videos")}},
        "stages": {
            "frames": {"params": {"fps": 3, "perception_size": [W, H]}},
            "tracks": {"backend": backend, "device": "cpu", "params": tracks_params},
        },
    }


@pytest.mark.slow
def test_frames_then_tracks_through_project(project_dir):
    torch.set_num_threads(1)
    project = Project.from_dict(catalog(project_dir), base_dir=project_dir)
    report = project.run(only=("frames", "tracks"), scheduler="sync")
    assert report.ok, report.failures
    (clip,) = project.clips()
    reader = project.reader("tracks", clip.clip_id)
    n_frames = project.reader("frames", clip.clip_id).array(FR.RGB_PERCEPTION).shape[0]
    attrs = reader.attrs()
    assert attrs[TK.ATTR_NUM_FRAMES] == n_frames == 9
    assert list(attrs[TK.ATTR_PERCEPTION_SIZE]) == [W, H] and attrs[TK.ATTR_BACKEND] == "torchvision"

    dets = reader.table(TK.DETECTIONS_TABLE)
    tracks = reader.table(TK.TRACKS_TABLE)
    assert dets.schema.names == TK.DETECTIONS_SCHEMA.names and tracks.schema.names == TK.TRACKS_SCHEMA.names
    d, t = dets.to_pandas(), tracks.to_pandas()
    counts = reader.array(TK.NUM_DETECTIONS)[:]
    assert counts.shape == (n_frames,) and counts.sum() == len(d)
    np.testing.assert_array_equal(counts, np.bincount(d[TK.COL_FRAME], minlength=n_frames))
    assert len(d) > 0 and d.groupby(TK.COL_FRAME).size().max() <= 4  # top-K per frame
    assert d[TK.COL_FRAME].between(0, n_frames - 1).all()
    assert set(d[TK.COL_CLASS]) <= set(THING_CLASSES)
    assert (d[TK.COL_CLASS] == np.array(THING_CLASSES)[d[TK.COL_CLASS_ID]]).all()
    assert (d[TK.COL_X2] <= W + 1e-3).all() and (d[TK.COL_Y2] <= H + 1e-3).all()
    # with n_init 1 every detection starts or continues a written track
    assert (d[TK.COL_TRACK_ID] >= 0).all() and len(t) == len(d)
    # a track appears at most once per frame; ids are 0..n-1 in order of first appearance
    assert not t.duplicated([TK.COL_FRAME, TK.COL_TRACK_ID]).any()
    first = t.groupby(TK.COL_TRACK_ID)[TK.COL_FRAME].min()
    assert list(first.index) == list(range(len(first))) and first.is_monotonic_increasing
    # each track row is its detection's row: same box and score (the detection's, not the Kalman's)
    merged = t.merge(d, on=[TK.COL_FRAME, TK.COL_DET_INDEX], suffixes=("", "_det"))
    assert len(merged) == len(t)
    for c in (*TK.BOX_COLUMNS, TK.COL_SCORE, TK.COL_TRACK_ID):
        np.testing.assert_array_equal(merged[c], merged[c + "_det"])

    again = project.run(only=("frames", "tracks"), scheduler="sync")
    assert again.executed == []  # fresh: nothing recomputed


@pytest.mark.slow
def test_tracking_at_a_higher_rate_through_project(project_dir):
    torch.set_num_threads(1)
    cat = catalog(project_dir, track_fps=10)
    cat["store"] = str(project_dir / "store_rate")
    project = Project.from_dict(cat, base_dir=project_dir)
    report = project.run(only=("frames", "tracks"), scheduler="sync")
    assert not report.ok  # the frames artifact has no tracking series yet: a clear error
    (failure,) = [f for f in report.failures if f.get("stage") == "tracks"]
    assert "track_fps" in str(failure) and "frames param" in str(failure)
    cat["stages"]["frames"]["params"]["track_fps"] = 10
    project = Project.from_dict(cat, base_dir=project_dir)
    report = project.run(only=("frames", "tracks"), scheduler="sync")
    assert report.ok, report.failures
    (clip,) = project.clips()
    reader = project.reader("tracks", clip.clip_id)
    attrs = reader.attrs()
    assert attrs[TK.ATTR_NUM_FRAMES] == 9 and attrs[TK.ATTR_TRACK_FPS] == 9.0
    d, t = reader.table(TK.DETECTIONS_TABLE).to_pandas(), reader.table(TK.TRACKS_TABLE).to_pandas()
    assert d[TK.COL_FRAME].between(0, 8).all() and t[TK.COL_FRAME].between(0, 8).all()
    np.testing.assert_array_equal(reader.array(TK.NUM_DETECTIONS)[:], np.bincount(d[TK.COL_FRAME], minlength=9))


@pytest.mark.slow
def test_sim_backend_on_a_video_clip_fails_clearly(project_dir):
    project = Project.from_dict(catalog(project_dir, backend="sim"), base_dir=project_dir)
    report = project.run(only=("frames", "tracks"), scheduler="sync")
    assert not report.ok
    (failure,) = [f for f in report.failures if f.get("stage") == "tracks"]
    assert "ground_truth_dir" in str(failure)


def test_track_clip_with_no_detections_and_many_detections():
    """track_clip on in-memory frames: an empty clip, then a frame holding more than K objects."""
    from stages.perception.deepsort.embedders import HistEmbedder
    from stages.perception.deepsort.tracker import TrackerParams
    from stages.tracks import track_clip

    class Truth:  # SessionTruth contract; n objects in frame f
        def __init__(self, counts):
            self.counts = counts

        def boxes(self, f):
            import pandas as pd

            n = self.counts[f]
            x = 10.0 + 15 * np.arange(n)
            return pd.DataFrame({"instance_id": np.arange(n), "class": "car", "x1": x, "y1": 100.0, "x2": x + 12,
                                 "y2": 120.0, "visible_fraction": 1.0, "truncation": 0.0, "depth_m": 10.0,
                                 "x": 0.0, "y": 0.0, "z": 10.0})

    images = np.zeros((6, H, W, 3), np.uint8)
    empty = det.SimDetector(Truth([0] * 6), "c_0", (W, H), (W, H), det.SimDetectorParams(fp_rate=0.0))
    dets, tracks = track_clip(empty, HistEmbedder(), images, np.arange(6), TrackerParams(), batch_size=4)
    assert dets.num_rows == 0 and tracks.num_rows == 0
    assert dets.schema == TK.DETECTIONS_SCHEMA and tracks.schema == TK.TRACKS_SCHEMA

    crowded = det.SimDetector(Truth([20] * 6), "c_0", (W, H), (W, H), det.SimDetectorParams(fp_rate=0.0), top_k=8)
    dets, tracks = track_clip(crowded, HistEmbedder(), images, np.arange(6), TrackerParams(), batch_size=4)
    d = dets.to_pandas()
    assert (d.groupby(TK.COL_FRAME).size() <= 8).all() and len(d) > 0
    assert tracks.num_rows > 0 and tracks.column(TK.COL_TRACK_ID).to_numpy().max() < tracks.num_rows
    # batch_size is an execution knob (left out of the fingerprint): any value, the same tables
    for batch_size in (1, 5):
        again = track_clip(crowded, HistEmbedder(), images, np.arange(6), TrackerParams(), batch_size=batch_size)
        assert again[0].equals(dets) and again[1].equals(tracks), batch_size


# ------------------------------------------------------------------ SynthHDD ---


@pytest.fixture(scope="module")
def synth_project(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tracks_synth")
    raw = {
        "store": str(tmp / "store"),
        "sources": {"demo": {"kind": "synth", "sessions": 2, "seed": 0, "size": [480, 270], "fps": 10,
                             "duration": 16, "workers": 1}},
        "stages": {
            "frames": {"params": {"fps": 3, "perception_size": [480, 270]}},
            "tracks": {"backend": "sim", "params": {}},
        },
    }
    project = Project.from_dict(raw, base_dir=tmp)
    report = project.run(only=("frames", "tracks"), scheduler="sync")
    assert report.ok, report.failures
    return project


def _truth_per_frame(project, clip):
    """Ground-truth boxes (perception px) of every sampled frame, and the sim detector that made them."""
    from stages.synth.truth import SessionTruth

    truth = SessionTruth.load(clip.meta.ground_truth_dir)
    frames = project.reader("frames", clip.clip_id)
    index = frames.table(FR.INDEX_TABLE).to_pandas()
    attrs = frames.attrs()
    src, per = attrs[FR.ATTR_SOURCE_SIZE], attrs[FR.ATTR_PERCEPTION_SIZE]
    scale = np.array([per[0] / src[0], per[1] / src[1]] * 2)
    detector = det.SimDetector(truth, clip.clip_id, tuple(src), tuple(per))
    out = []
    for f in index[FR.COL_SOURCE_FRAME]:
        gt = truth.boxes(int(f))
        boxes = gt[["x1", "y1", "x2", "y2"]].to_numpy(float).reshape(-1, 4) * scale
        p = detector.detection_probability(gt.visible_fraction.to_numpy(), gt.depth_m.to_numpy(),
                                           boxes[:, 3] - boxes[:, 1])
        out.append((gt.instance_id.to_numpy(), boxes, p, gt["class"].to_numpy()))
    return out


@pytest.mark.slow
def test_sim_detection_precision_recall_on_synthhdd(synth_project):
    from stages.perception.deepsort.matching import iou_xyxy

    n_true = n_det = n_gt = 0
    expected_recall = []
    for clip in synth_project.clips():
        gts = _truth_per_frame(synth_project, clip)
        d = synth_project.reader("tracks", clip.clip_id).table(TK.DETECTIONS_TABLE).to_pandas()
        for f, (ids, boxes, p, cls) in enumerate(gts):
            rows = d[d[TK.COL_FRAME] == f]
            for _, r in rows.iterrows():
                k = np.flatnonzero(ids == r[TK.COL_INSTANCE_ID])
                box = r[list(TK.BOX_COLUMNS)].to_numpy(float)
                n_true += bool(len(k)) and iou_xyxy(boxes[k[0]], box[None])[0] >= 0.5 and r[TK.COL_CLASS] == cls[k[0]]
            n_det += len(rows)
            n_gt += len(ids)
            expected_recall.extend(p)
    recall = (n_true / n_gt) if n_gt else 0.0
    precision = n_true / max(n_det, 1)
    print(f"precision {precision:.3f} recall {recall:.3f} expected {np.mean(expected_recall):.3f} ({n_gt} gt, {n_det} det)")
    assert n_gt > 200 and n_det > 50
    # Calibrated scores >= 0.5 bound the false share at ~10% (plus true detections whose
    # jitter pushes IoU under 0.5, rare at <= 0.1 relative noise); recall should be the
    # model's mean detection probability, less the few true detections scored < 0.5.
    assert precision >= 0.85, precision
    assert 0.8 * np.mean(expected_recall) - 0.02 <= recall <= np.mean(expected_recall) + 0.03, (
        recall, np.mean(expected_recall))


@pytest.mark.slow
def test_sim_tracking_mota_idf1_hota_on_synthhdd(synth_project):
    from stages.perception.deepsort.metrics import tracking_metrics

    results = []
    for clip in synth_project.clips():
        gts = _truth_per_frame(synth_project, clip)
        reader = synth_project.reader("tracks", clip.clip_id)
        t = reader.table(TK.TRACKS_TABLE).to_pandas()
        d = reader.table(TK.DETECTIONS_TABLE).to_pandas()
        # ground truth = objects the detector model can see at all (p > 0.3: visible, near enough)
        gt_ids = [ids[p > 0.3] for ids, _, p, _ in gts]
        gt_boxes = [b[p > 0.3] for _, b, p, _ in gts]
        frames = range(len(gts))
        pick = lambda df, col: [df[df[TK.COL_FRAME] == f][col].to_numpy() for f in frames]  # noqa: E731
        boxes = lambda df: [df[df[TK.COL_FRAME] == f][list(TK.BOX_COLUMNS)].to_numpy(float) for f in frames]  # noqa: E731
        ours = tracking_metrics(gt_ids, gt_boxes, pick(t, TK.COL_TRACK_ID), boxes(t))
        true_dets = d[d[TK.COL_INSTANCE_ID] >= 0]
        oracle = tracking_metrics(gt_ids, gt_boxes, pick(true_dets, TK.COL_INSTANCE_ID), boxes(true_dets))
        results.append((clip.clip_id, ours, oracle))
        print(clip.clip_id, "deep sort", ours, "oracle", oracle)
    for clip_id, ours, oracle in results:
        # Oracle = the detections labelled with their true ids: the ceiling this detector
        # allows (MOTA 0.59-0.68, IDF1 0.76-0.82 here).  Deep SORT at 3 fps with the hist
        # embedder measured MOTA 0.46-0.51, IDF1 0.48-0.58, HOTA 0.35-0.48 on these two
        # short sessions (7-12 objects each); it loses the first frame of every track
        # (n_init 2) and some identities after occlusions.  Bounds ~0.1 below.
        assert ours["MOTA"] >= 0.35 and ours["MOTA"] >= oracle["MOTA"] - 0.3, (clip_id, ours, oracle)
        assert ours["IDF1"] >= 0.4 and ours["IDF1"] >= oracle["IDF1"] - 0.4, (clip_id, ours, oracle)
        assert ours["HOTA"] >= 0.28, (clip_id, ours, oracle)


def test_the_default_hub_weights_file_is_part_of_the_fingerprint(tmp_path, monkeypatch):
    """weights unset + torchvision: the torch hub COCO file that would be loaded is hashed by content."""
    from pipeline.fingerprint import FileIdentity
    from pipeline.plan import content_digests
    from stages.perception.detection import hub_weights_path
    from stages.tracks import TracksParams

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    params = TracksParams()
    assert params.content_paths("torchvision") == {} and params.content_paths("sim") == {}
    path = hub_weights_path(params.arch)
    os.makedirs(os.path.dirname(path))
    with open(path, "wb") as f:
        f.write(b"coco v1")
    assert params.content_paths("torchvision") == {"weights@hub": path}
    assert params.content_paths("sim") == {}
    first = content_digests(params, "torchvision", str(tmp_path), FileIdentity())
    with open(path, "wb") as f:
        f.write(b"coco v2")
    assert content_digests(params, "torchvision", str(tmp_path), FileIdentity()) != first
    assert content_digests(params, "sim", str(tmp_path), FileIdentity()) == {}
