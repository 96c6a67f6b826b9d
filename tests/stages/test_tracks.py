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

import numpy as np
import pytest
import torch

from pipeline.api import Project
from schemas import frames as FS
from schemas import tracks as TS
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
    n_frames = project.reader("frames", clip.clip_id).array(FS.RGB_PERCEPTION).shape[0]
    attrs = reader.attrs()
    assert attrs[TS.ATTR_NUM_FRAMES] == n_frames == 9
    assert list(attrs[TS.ATTR_PERCEPTION_SIZE]) == [W, H] and attrs[TS.ATTR_BACKEND] == "torchvision"

    dets = reader.table(TS.DETECTIONS_TABLE)
    tracks = reader.table(TS.TRACKS_TABLE)
    assert dets.schema.names == TS.DETECTIONS_SCHEMA.names and tracks.schema.names == TS.TRACKS_SCHEMA.names
    d, t = dets.to_pandas(), tracks.to_pandas()
    counts = reader.array(TS.NUM_DETECTIONS)[:]
    assert counts.shape == (n_frames,) and counts.sum() == len(d)
    np.testing.assert_array_equal(counts, np.bincount(d[TS.COL_FRAME], minlength=n_frames))
    assert len(d) > 0 and d.groupby(TS.COL_FRAME).size().max() <= 4  # top-K per frame
    assert d[TS.COL_FRAME].between(0, n_frames - 1).all()
    assert set(d[TS.COL_CLASS]) <= set(THING_CLASSES)
    assert (d[TS.COL_CLASS] == np.array(THING_CLASSES)[d[TS.COL_CLASS_ID]]).all()
    assert (d[TS.COL_X2] <= W + 1e-3).all() and (d[TS.COL_Y2] <= H + 1e-3).all()
    # with n_init 1 every detection starts or continues a written track
    assert (d[TS.COL_TRACK_ID] >= 0).all() and len(t) == len(d)
    # a track appears at most once per frame; ids are 0..n-1 in order of first appearance
    assert not t.duplicated([TS.COL_FRAME, TS.COL_TRACK_ID]).any()
    first = t.groupby(TS.COL_TRACK_ID)[TS.COL_FRAME].min()
    assert list(first.index) == list(range(len(first))) and first.is_monotonic_increasing
    # each track row is its detection's row: same box and score (the detection's, not the Kalman's)
    merged = t.merge(d, on=[TS.COL_FRAME, TS.COL_DET_INDEX], suffixes=("", "_det"))
    assert len(merged) == len(t)
    for c in (*TS.BOX_COLUMNS, TS.COL_SCORE, TS.COL_TRACK_ID):
        np.testing.assert_array_equal(merged[c], merged[c + "_det"])

    again = project.run(only=("frames", "tracks"), scheduler="sync")
    assert again.executed == []  # fresh: nothing recomputed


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
    assert dets.schema == TS.DETECTIONS_SCHEMA and tracks.schema == TS.TRACKS_SCHEMA

    crowded = det.SimDetector(Truth([20] * 6), "c_0", (W, H), (W, H), det.SimDetectorParams(fp_rate=0.0), top_k=8)
    dets, tracks = track_clip(crowded, HistEmbedder(), images, np.arange(6), TrackerParams(), batch_size=4)
    d = dets.to_pandas()
    assert (d.groupby(TS.COL_FRAME).size() <= 8).all() and len(d) > 0
    assert tracks.num_rows > 0 and tracks.column(TS.COL_TRACK_ID).to_numpy().max() < tracks.num_rows
