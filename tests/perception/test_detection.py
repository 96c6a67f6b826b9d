"""Detection backends: the sim noise model's statistics and the torchvision loader.

The sim tests use a small procedural truth (objects at known depth and
visibility) exposing the SessionTruth ``boxes`` contract; the torchvision
tests build randomly initialised Mask R-CNNs, save their state dicts to
tmp_path and load them through the real loading code with sockets disabled.
"""
import socket
import time

import numpy as np
import pandas as pd
import pytest
import torch

from schemas.labelspace import THING_CLASSES, THING_INDEX
from stages.perception import detection as det
from stages.perception.deepsort.embedders import CnnEmbedder, EmbedderParams
from stages.perception.deepsort.matching import iou_xyxy

SRC = (1280, 720)
PER = (640, 360)


class GridTruth:
    """n objects per frame spread over the image; depth and visibility vary by instance."""

    def __init__(self, n=12, depths=(10.0, 80.0), visible=(0.2, 1.0), classes=("car", "person")):
        self.n, self.depths, self.visible, self.classes = n, depths, visible, classes

    def boxes(self, frame):
        rows = []
        for i in range(self.n):
            depth = np.interp(i % 6, [0, 5], self.depths)
            vis = np.interp(i // 6 % 2, [0, 1], self.visible)
            h = 3000.0 / depth  # source px
            w = 1.5 * h
            cx = 80 + (i * 97) % (SRC[0] - 160)
            cy = 300 + 40 * (i % 3)
            rows.append(dict(instance_id=100 + i, **{"class": self.classes[i % len(self.classes)]},
                             x1=cx - w / 2, y1=cy - h / 2, x2=cx + w / 2, y2=cy + h / 2,
                             visible_fraction=vis, truncation=0.0, depth_m=depth, x=0.0, y=0.0, z=depth))
        return pd.DataFrame(rows, columns=["instance_id", "class", "x1", "y1", "x2", "y2", "visible_fraction",
                                           "truncation", "depth_m", "x", "y", "z"])


def sim(truth, clip="c_000000", threshold=0.5, top_k=50, **kw):
    return det.SimDetector(truth, clip, SRC, PER, det.SimDetectorParams(**kw), threshold, top_k)


def collect(detector, truth, frames):
    """Per (frame, gt object): detected?, IoU; plus every detection's score and truth flag.

    A detection is true when it carries a ground-truth instance id and overlaps
    that object's (perception px) box with IoU >= 0.5.
    """
    recs, scores, true = [], [], []
    scale = np.array([PER[0] / SRC[0], PER[1] / SRC[1]] * 2)
    for f in frames:
        gt = truth.boxes(f)
        gboxes = gt[["x1", "y1", "x2", "y2"]].to_numpy(float).reshape(-1, 4) * scale
        gids = gt.instance_id.to_numpy()
        d = detector.detect_frame(f)
        ious = np.zeros(len(d))
        for k in range(len(d)):
            g = np.flatnonzero(gids == d.instance_ids[k])
            ious[k] = iou_xyxy(gboxes[g[0]], d.boxes[k : k + 1])[0] if len(g) else 0.0
        for i, gid in enumerate(gids):
            hit = np.flatnonzero(d.instance_ids == gid)
            recs.append((gt.depth_m.iat[i], gt.visible_fraction.iat[i], len(hit) > 0, ious[hit[0]] if len(hit) else 0.0))
        scores.extend(d.scores)
        true.extend(ious >= 0.5)
    return pd.DataFrame(recs, columns=["depth", "vis", "hit", "iou"]), np.array(scores), np.array(true, bool)


def test_sim_precision_recall_and_noise_trends():
    truth = GridTruth()
    detector = sim(truth)
    recs, scores, true = collect(detector, truth, range(200))
    precision = true.mean()
    recall = recs.hit.mean()
    # Expected recall = mean detection probability (0.34 over this grid: half the objects are
    # 20% visible) times P(calibrated score >= 0.5 | true), which is ~1 with several objects in view.
    p = detector.detection_probability(recs.vis.to_numpy(), recs.depth.to_numpy(), np.full(len(recs), 100.0))
    assert 0.85 * p.mean() <= recall <= p.mean() + 0.03
    assert precision >= 0.9  # calibrated scores >= 0.5 admit at most ~10% false detections
    near, far = recs[recs.depth <= 20], recs[recs.depth >= 70]
    assert near.hit.mean() > far.hit.mean() + 0.2  # misses grow with distance
    visible, occluded = recs[recs.vis >= 0.9], recs[recs.vis <= 0.3]
    assert visible.hit.mean() > occluded.hit.mean() + 0.3  # ... and with occlusion
    assert near[near.hit].iou.mean() > far[far.hit].iou.mean()  # jitter grows with distance
    assert near[near.hit].iou.mean() > 0.8


def test_sim_scores_are_calibrated():
    truth = GridTruth(n=4, depths=(20.0, 60.0), visible=(0.6, 0.6))
    _, scores, true = collect(sim(truth, threshold=0.0, fp_rate=2.0), truth, range(300))
    assert (~true).sum() > 300 and true.sum() > 300
    edges = np.linspace(0, 1, 6)
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (scores >= lo) & (scores < hi)
        if inside.sum() >= 50:  # fraction of true detections in a score bin ~ the bin's mean score
            assert abs(true[inside].mean() - scores[inside].mean()) < 0.08, (lo, hi)


def test_sim_is_seeded_by_clip_and_params():
    truth = GridTruth()
    a = sim(truth, clip="s_000000").detect_frame(7)
    b = sim(truth, clip="s_000000").detect_frame(7)
    c = sim(truth, clip="s_000300").detect_frame(7)
    d = sim(truth, clip="s_000000", seed=1).detect_frame(7)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert not np.array_equal(a.scores, c.scores) and not np.array_equal(a.scores, d.scores)
    assert det.clip_seed("s_000000") == det.clip_seed("s_000000") != det.clip_seed("s_000300")


def test_sim_top_k_empty_and_boxes_in_frame():
    crowded = GridTruth(n=120, depths=(8.0, 15.0), visible=(1.0, 1.0))
    d = sim(crowded, top_k=20).detect_frame(0)
    assert len(d) == 20
    assert np.all(np.diff(d.scores) <= 0)
    assert np.all(d.boxes[:, [0, 2]] >= 0) and np.all(d.boxes[:, [0, 2]] <= PER[0])
    assert np.all(d.boxes[:, [1, 3]] >= 0) and np.all(d.boxes[:, [1, 3]] <= PER[1])
    assert set(d.class_ids.tolist()) <= {THING_INDEX["car"], THING_INDEX["person"]}
    empty = sim(GridTruth(n=0), fp_rate=3.0).detect_frame(0)
    assert len(empty) == 0 and empty.boxes.shape == (0, 4)  # no objects -> FPs score 0


def test_sim_rejects_unknown_fp_class():
    with pytest.raises(ValueError, match="fp_classes"):
        sim(GridTruth(), fp_classes=("dragon",))


def test_coco_mapping():
    table = det.coco_to_thing()
    assert table.shape == (91,)
    assert table[3] == THING_INDEX["car"] and table[1] == THING_INDEX["person"]
    assert table[8] == THING_INDEX["truck"] and table[6] == THING_INDEX["bus"] and table[7] == THING_INDEX["train"]
    assert table[2] == THING_INDEX["bicycle"] and table[4] == THING_INDEX["motorcycle"]
    assert table[5] == -1 and table[0] == -1  # airplane, background
    assert sorted(table[table >= 0].tolist()) == list(range(len(THING_CLASSES)))


@pytest.fixture
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture
def tiny_detector_weights(tmp_path):
    torch.manual_seed(0)
    params = det.TorchvisionDetectorParams(backbone="resnet18", min_size=128, max_size=256)
    path = tmp_path / "maskrcnn_r18.pt"
    model = det.build_maskrcnn(params)
    with torch.no_grad():  # make COCO label 8 (truck) win the random classifier, so mapping is visible
        model.roi_heads.box_predictor.cls_score.bias[8] += 6.0
    torch.save(model.state_dict(), path)
    return params, str(path)


@pytest.mark.slow
def test_torchvision_loads_local_weights_and_maps_classes(tiny_detector_weights, no_network):
    torch.set_num_threads(1)
    params, path = tiny_detector_weights
    params = det.TorchvisionDetectorParams(**{**params.__dict__, "weights": path, "batch_size": 2})
    # the random head scores truck ~0.3: threshold 0 keeps them all, top-K cuts them
    detector = det.TorchvisionDetector(params, "cpu", score_threshold=0.0, top_k=5)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, 90, 160, 3), dtype=np.uint8)
    t0 = time.perf_counter()
    out = detector.detect(images)
    assert time.perf_counter() - t0 < 20
    assert len(out) == 3
    for d in out:
        assert d.boxes.shape == (len(d), 4) and len(d) <= 5
        assert np.all(np.diff(d.scores) <= 0)
        assert np.all((d.class_ids >= 0) & (d.class_ids < len(THING_CLASSES)))
        assert np.all(d.boxes[:, 2] <= 160 + 1e-3) and np.all(d.boxes[:, 3] <= 90 + 1e-3)
        assert np.all(d.instance_ids == -1)
    assert sum(len(d) for d in out) > 0
    assert all(np.all(d.class_ids == THING_INDEX["truck"]) for d in out)  # COCO 8 -> truck
    assert detector.model.roi_heads.mask_head is None  # masks switched off


def test_torchvision_weights_errors(tiny_detector_weights, tmp_path, no_network):
    params, path = tiny_detector_weights
    missing = det.TorchvisionDetectorParams(backbone="resnet18", weights=str(tmp_path / "nope.pt"))
    with pytest.raises(det.WeightsError, match="does not exist"):
        det.TorchvisionDetector(missing)
    wrong = det.TorchvisionDetectorParams(backbone="resnet34", weights=path, min_size=128, max_size=256)
    with pytest.raises(det.WeightsError, match="do not match"):
        det.TorchvisionDetector(wrong)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(det.WeightsError, match="cannot read"):
        det.TorchvisionDetector(det.TorchvisionDetectorParams(backbone="resnet18", weights=str(junk)))


def test_torchvision_without_weights_never_downloads(tmp_path, monkeypatch, no_network):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    with pytest.raises(det.WeightsError, match="allow_download"):
        det.TorchvisionDetector(det.TorchvisionDetectorParams())
    with pytest.raises(det.WeightsError, match="set params.weights"):
        det.TorchvisionDetector(det.TorchvisionDetectorParams(backbone="resnet18"))
    with pytest.raises(ValueError, match="unknown arch"):
        det.build_maskrcnn(det.TorchvisionDetectorParams(arch="yolo"))


@pytest.mark.slow
def test_torchvision_finds_official_file_in_hub_cache(tmp_path, monkeypatch, no_network):
    """The default resnet50 Mask R-CNN, random init, placed where torch hub caches the COCO file."""
    torch.set_num_threads(1)
    hub = tmp_path / "hub"
    (hub / "checkpoints").mkdir(parents=True)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    params = det.TorchvisionDetectorParams(min_size=160, max_size=320)
    name = det._official_weights(params.arch).url.rsplit("/", 1)[-1]
    torch.save(det.build_maskrcnn(params).state_dict(), hub / "checkpoints" / name)
    assert det.resolve_weights(params) == str(hub / "checkpoints" / name)
    out = det.TorchvisionDetector(params, score_threshold=0.0, top_k=3).detect(np.zeros((1, 90, 160, 3), np.uint8))
    assert len(out) == 1 and len(out[0]) <= 3


def test_cnn_embedder_random_resnet18(tmp_path, no_network):
    import torchvision

    torch.manual_seed(0)
    torch.set_num_threads(1)
    path = tmp_path / "r18.pt"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    emb = CnnEmbedder(EmbedderParams(kind="cnn", weights=str(path), crop_size=(64, 64)))
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 200, 3), dtype=np.uint8)
    boxes = np.array([[10, 10, 60, 80], [10, 10, 60, 80], [100, 20, 190, 110], [-5, -5, 3, 3]], float)
    f = emb(img, boxes)
    assert f.shape == (4, 512) and f.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(f[0], f[1], atol=1e-6)
    assert emb(img, np.zeros((0, 4))).shape == (0, 512)
    with pytest.raises(ValueError, match="embedder_weights"):
        CnnEmbedder(EmbedderParams(kind="cnn"))
