"""Tracking quality: sim detector + hist embedder + Deep SORT on a rendered scene, scored by TrackEval.

The scene is a small painter's-algorithm world at perception size: boxes of
distinct colours at depths 8-60 m, moving laterally ~2.4 m/s and mostly
approaching (ego ~5 m/s), projected with an 80 deg camera and sampled at 3 fps,
occluding each other.
Ground truth = every object at least 30 % visible.  The detector is the real
`sim` backend at its default noise reading this scene through the
SessionTruth ``boxes`` contract.
"""
import numpy as np
import pandas as pd

from stages.perception.deepsort.embedders import HistEmbedder
from stages.perception.deepsort.metrics import tracking_metrics
from stages.perception.deepsort.tracker import Tracker
from stages.perception.detection import SimDetector, SimDetectorParams

W, H = 640, 360
FOCAL = 380.0  # px: 80 deg horizontal field of view at 640 px
COLUMNS = ["instance_id", "class", "x1", "y1", "x2", "y2", "visible_fraction", "truncation", "depth_m", "x", "y", "z"]


class Scene:
    def __init__(self, n=10, frames=45, seed=3):
        rng = np.random.default_rng(seed)
        self.frames = frames
        self.depth0 = rng.uniform(8, 60, n)
        self.ddepth = rng.uniform(-2.0, 0.5, n)  # m per step (ego at ~5 m/s closes in on most)
        self.x0 = rng.uniform(-12, 12, n)  # lateral position, m
        self.vx = rng.normal(0, 0.8, n)  # lateral m per step (~2.4 m/s)
        self.cls = rng.choice(["car", "person"], n, p=[0.7, 0.3])
        self.colour = rng.integers(0, 256, (n, 3))
        self.n = n
        self._cache = {}

    def boxes_at(self, f):
        depth = np.maximum(self.depth0 + self.ddepth * f, 4.0)
        h = np.where(self.cls == "car", 1.5, 1.7) * FOCAL / depth
        w = np.where(self.cls == "car", 1.6 * h, 0.4 * h)
        cx = W / 2 + FOCAL * (self.x0 + self.vx * f) / depth
        bottom = H / 2 + FOCAL * 1.4 / depth  # ground contact point of a camera 1.4 m up
        return np.stack([cx - w / 2, bottom - h, cx + w / 2, bottom], axis=1), depth

    def render(self, f):
        if f not in self._cache:
            self._cache[f] = self._render(f)
        return self._cache[f]

    def _render(self, f):
        boxes, depth = self.boxes_at(f)
        img = np.full((H, W, 3), 100, np.uint8)
        owner = np.full((H, W), -1)
        for i in np.argsort(-depth):  # far first
            x1, y1, x2, y2 = np.clip(np.round(boxes[i]), 0, [W, H, W, H]).astype(int)
            img[y1:y2, x1:x2] = self.colour[i]
            owner[y1:y2, x1:x2] = i
        area = np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1)
        visible = np.bincount(owner[owner >= 0], minlength=self.n) / area
        return img, boxes, depth, visible

    def boxes(self, f):  # SessionTruth contract (source px = perception px here)
        _, boxes, depth, visible = self.render(f)
        keep = visible > 0
        return pd.DataFrame(
            {"instance_id": np.arange(self.n)[keep], "class": self.cls[keep], "x1": boxes[keep, 0],
             "y1": boxes[keep, 1], "x2": boxes[keep, 2], "y2": boxes[keep, 3], "visible_fraction": visible[keep],
             "truncation": 0.0, "depth_m": depth[keep], "x": 0.0, "y": 0.0, "z": depth[keep]},
            columns=COLUMNS,
        )


def run_scene(scene, detector_params=SimDetectorParams(), oracle=False):
    """TrackEval metrics of Deep SORT (or, with ``oracle``, of the detections labelled with their true ids)."""
    detector = SimDetector(scene, "scene_000000", (W, H), (W, H), detector_params, score_threshold=0.5)
    tracker, emb = Tracker(), HistEmbedder()
    per_frame = []
    for f in range(scene.frames):
        img, boxes, _, visible = scene.render(f)
        d = detector.detect_frame(f)
        tracker.step(f, d.boxes, d.class_ids, emb(img, d.boxes))
        per_frame.append((d, boxes, visible))
    tr_ids = [[] for _ in range(scene.frames)]
    tr_boxes = [[] for _ in range(scene.frames)]
    if oracle:  # perfect association: the upper bound the detector allows
        for f, (d, _, _) in enumerate(per_frame):
            for k in np.flatnonzero(d.instance_ids >= 0):
                tr_ids[f].append(d.instance_ids[k])
                tr_boxes[f].append(d.boxes[k])
    for new_id, t in enumerate([] if oracle else tracker.finish()):
        for f, k, _ in t.history:
            tr_ids[f].append(new_id)
            tr_boxes[f].append(per_frame[f][0].boxes[k])
    gt_ids, gt_boxes = [], []
    for d, boxes, visible in per_frame:
        inside = (boxes[:, 2] > 0) & (boxes[:, 0] < W)
        keep = (visible >= 0.3) & inside
        gt_ids.append(np.flatnonzero(keep))
        gt_boxes.append(np.clip(boxes[keep], 0, [W, H, W, H]))
    return tracking_metrics(gt_ids, gt_boxes, [np.array(i) for i in tr_ids], [np.array(b).reshape(-1, 4) for b in tr_boxes])


def test_mota_idf1_hota_on_rendered_scene():
    for seed in (3, 5):
        scene = Scene(seed=seed)
        m = run_scene(scene)
        oracle = run_scene(scene, oracle=True)
        # The oracle (detections with their true ids) is what this detector allows: MOTA
        # ~0.65-0.70, IDF1 ~0.8 (recall is ~0.5 on the partly occluded and far objects).
        # Measured with the defaults on seeds 3-6: MOTA 0.48-0.57, IDF1 0.58-0.72, HOTA
        # 0.44-0.51; most of the gap is n_init (objects seen only in isolated frames never
        # confirm).  With Deep SORT's 30 fps Kalman noise IDF1 falls to 0.45-0.48 and with
        # max_age 2 to 0.38-0.43, so the IDF1 bound catches a mistuned or broken motion model.
        assert m["MOTA"] >= 0.4 and m["MOTA"] >= oracle["MOTA"] - 0.3, (m, oracle)
        assert m["IDF1"] >= 0.52 and m["IDF1"] >= oracle["IDF1"] - 0.3, (m, oracle)
        assert m["HOTA"] >= 0.4, (m, oracle)
        assert m["IDSW"] <= 8, m


def test_noisier_detector_scores_lower():
    scene = Scene(seed=3)
    clean = run_scene(scene, SimDetectorParams(fp_rate=0.0, jitter=0.01, jitter_per_m=0.0, range_half_m=1e6))
    noisy = run_scene(scene, SimDetectorParams(fp_rate=2.0, jitter=0.08, jitter_per_m=0.003, range_half_m=30.0))
    assert clean["MOTA"] > noisy["MOTA"] + 0.1
    assert clean["HOTA"] > noisy["HOTA"]
