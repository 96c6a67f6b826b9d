"""Deep SORT track life cycle on rendered scenes: crossings, occlusions, deletion.

Scenes are real images (textured background, flat-coloured boxes) so the
`hist` embedder sees what it would see on SynthHDD; detections are the true
boxes unless a test says otherwise.  Steps are sampled frames (3 fps).
"""
import numpy as np
import pytest

from stages.perception.deepsort.embedders import HistEmbedder
from stages.perception.deepsort.tracker import CONFIRMED, Tracker, TrackerParams

W, H = 640, 360


def render(boxes_colours, seed=0):
    """boxes_colours: list of (xyxy, rgb), drawn in order (last on top) -> (H, W, 3) uint8."""
    rng = np.random.default_rng(seed)
    img = (rng.integers(60, 110, (H, W, 1)) + rng.integers(0, 15, (H, W, 3))).astype(np.uint8)
    for box, colour in boxes_colours:
        x1, y1, x2, y2 = np.clip(np.round(box), 0, [W, H, W, H]).astype(int)
        img[y1:y2, x1:x2] = colour
    return img


def run(tracker, frames):
    """frames: list of list of (gt_id, xyxy, rgb, class_id, detected) -> gt_id -> set of track ids."""
    emb = HistEmbedder()
    seen: dict[int, list[int]] = {}
    for f, objs in enumerate(frames):
        img = render([(b, c) for _, b, c, _, _ in objs], seed=f)
        dets = [(g, b, k) for g, b, _, k, d in objs if d]
        boxes = np.array([b for _, b, _ in dets], dtype=float).reshape(-1, 4)
        cls = np.array([k for _, _, k in dets], dtype=int)
        for a in tracker.step(f, boxes, cls, emb(img, boxes)):
            seen.setdefault(dets[a.det_index][0], []).append(a.track_id)
    return seen


def box(cx, cy, w=60, h=45):
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dtype=float)


def test_crossing_pair_keeps_identities():
    frames = []
    for f in range(16):
        a = box(80 + 32 * f, 200)  # red, moving right, drawn on top
        b = box(560 - 32 * f, 204)  # blue, moving left, occluded while crossing
        frames.append([(1, b, (30, 40, 210), 0, True), (0, a, (210, 40, 30), 0, True)])
    tracker = Tracker()
    seen = run(tracker, frames)
    assert len(set(seen[0])) == 1 and len(set(seen[1])) == 1
    assert set(seen[0]) != set(seen[1])
    assert len(tracker.finish()) == 2


def test_short_occlusion_survives_long_one_deletes():
    params = TrackerParams(max_age=4)
    objs = lambda f, det: [(0, box(100 + 10 * f, 200), (40, 200, 40), 0, det)]  # noqa: E731
    # missed for 3 steps (<= max_age): same track afterwards
    frames = [objs(f, not 5 <= f < 8) for f in range(12)]
    seen = run(Tracker(params), frames)
    assert len(set(seen[0])) == 1

    # missed for 5 steps (> max_age): the track is deleted, a new one starts
    tracker = Tracker(params)
    frames = [objs(f, not 5 <= f < 10) for f in range(10)]
    run(tracker, frames)
    assert tracker.tracks == []  # deleted after max_age misses ...
    assert len(tracker.finish()) == 1  # ... but still written: it was confirmed
    tracker = Tracker(params)
    frames = [objs(f, not 5 <= f < 10) for f in range(14)]
    seen = run(tracker, frames)
    assert len(set(seen[0])) == 2


def test_tentative_track_dies_on_first_miss_and_is_not_written():
    tracker = Tracker(TrackerParams(n_init=2))
    frames = [[(0, box(300, 200), (200, 200, 40), 0, True)]] + [[]] * 3
    run(tracker, frames)
    assert tracker.tracks == [] and tracker.finish() == []


def test_n_init_confirms_after_consecutive_hits():
    for n_init in (1, 2, 3):
        tracker = Tracker(TrackerParams(n_init=n_init))
        states = []
        for f in range(4):
            img = render([(box(300 + 5 * f, 200), (200, 50, 50))], seed=f)
            b = box(300 + 5 * f, 200)[None]
            tracker.step(f, b, np.zeros(1, int), HistEmbedder()(img, b))
            states.append(tracker.tracks[0].state == CONFIRMED)
        assert states == [f + 1 >= n_init for f in range(4)], n_init


def test_class_aware_matching():
    frames = [[(0, box(300, 200), (200, 50, 50), 0 if f < 4 else 1, True)] for f in range(8)]
    seen_aware = run(Tracker(TrackerParams(class_aware=True)), frames)
    seen_agnostic = run(Tracker(TrackerParams(class_aware=False)), frames)
    assert len(set(seen_aware[0])) == 2
    assert len(set(seen_agnostic[0])) == 1


def test_zero_detections():
    tracker = Tracker()
    for f in range(5):
        assert tracker.step(f, np.zeros((0, 4)), np.zeros(0, int), np.zeros((0, 256))) == []
    assert tracker.finish() == []


def test_rejects_bad_params():
    with pytest.raises(ValueError, match="max_age"):
        TrackerParams(max_age=0)
