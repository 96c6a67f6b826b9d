"""Offline stitching, tracking at a higher rate than the model samples, correlated sim misses.

Sequences are built from known boxes through the real `sim` detector (noise off
where a test needs exact boxes) and the real hist embedder on rendered frames,
then tracked by the real Deep SORT and `stages.tracks.track_clip`.
"""
import numpy as np
import pandas as pd
import pytest

from schemas import tracks as TK
from stages.perception.deepsort.embedders import HistEmbedder
from stages.perception.deepsort.stitching import Fragment, StitchParams, stitch, stitch_by_identity
from stages.perception.deepsort.tracker import TrackerParams, rate_defaults
from stages.perception.detection import FrameDetections, SimDetector, SimDetectorParams
from stages.tracks import Stitching, TracksParams, track_clip

W, H = 640, 360
EXACT = SimDetectorParams(p_max=1.0, min_visible=0.0, range_half_m=1e9, min_height_px=0.0, jitter=0.0,
                          jitter_per_m=0.0, fp_rate=0.0, miss_correlation_s=0.0)
COLUMNS = ["instance_id", "class", "x1", "y1", "x2", "y2", "visible_fraction", "truncation", "depth_m", "x", "y", "z"]


class Paths:
    """Objects on straight lines (source px = perception px), each hidden in given frames.

    objects: list of (x0, y0, vx, vy, h, colour) per source frame; hidden: {instance: set of frames}.
    """

    def __init__(self, objects, hidden=None, aspect=1.4):
        self.objects, self.hidden, self.aspect = objects, hidden or {}, aspect

    def boxes_at(self, f):
        out = []
        for i, (x0, y0, vx, vy, h, _) in enumerate(self.objects):
            if f in self.hidden.get(i, ()):
                continue
            cx, cy, w = x0 + vx * f, y0 + vy * f, h * self.aspect
            out.append((i, cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
        return out

    def boxes(self, f):  # the SessionTruth contract the sim detector reads
        rows = [dict(instance_id=i, **{"class": "car"}, x1=a, y1=b, x2=c, y2=d, visible_fraction=1.0,
                     truncation=0.0, depth_m=10.0, x=0.0, y=0.0, z=10.0) for i, a, b, c, d in self.boxes_at(f)]
        return pd.DataFrame(rows, columns=COLUMNS)

    def image(self, f):
        img = np.full((H, W, 3), 100, np.uint8)
        for i, a, b, c, d in self.boxes_at(f):  # hidden objects are not drawn either
            x1, y1, x2, y2 = np.clip(np.round([a, b, c, d]), 0, [W, H, W, H]).astype(int)
            img[y1:y2, x1:x2] = self.objects[i][5]
        return img


def run(paths, source_frames, keep_every=1, mode="motion", tracker=None, fps=3.0, detector_params=EXACT,
        scrub=False):
    detector = SimDetector(paths, "seq_000000", (W, H), (W, H), detector_params, source_fps=30.0)
    if scrub:  # what tracking sees with the ground-truth instance ids removed
        inner = detector

        class Scrubbed:
            def detect(self, images, frames):
                return [FrameDetections(d.boxes, d.scores, d.class_ids, np.full(len(d), -1, np.int64))
                        for d in inner.detect(images, frames)]
        detector = Scrubbed()
    images = np.stack([paths.image(int(f)) for f in source_frames])
    tracker = tracker or TracksParams().tracker(fps)
    stitching = Stitching(mode, TracksParams().stitching(fps))
    return track_clip(detector, HistEmbedder(), images, np.asarray(source_frames), tracker, 4, keep_every,
                      stitching)


def ids_of(tracks, column):
    return sorted(set(tracks.column(column).to_pylist()))


def test_a_missed_object_gets_two_tracks_and_one_object_after_stitching():
    # one car crossing at 3 fps (10 source frames per step), missed for 8 steps (2.7 s > max_age 2 s)
    paths = Paths([(40, 200, 1.2, 0.0, 60, (200, 30, 30))], hidden={0: set(range(100, 180))})
    frames = np.arange(0, 300, 10)
    _, off = run(paths, frames, mode="off")
    _, on = run(paths, frames, mode="motion")
    assert len(ids_of(off, TK.COL_TRACK_ID)) == 2 and len(ids_of(off, TK.COL_OBJECT_ID)) == 2
    assert len(ids_of(on, TK.COL_TRACK_ID)) == 2 and ids_of(on, TK.COL_OBJECT_ID) == [0]


def test_a_crossing_pair_keeps_two_objects_through_a_joint_miss():
    # two cars of different colours cross; both are missed around the crossing for 8 steps
    hidden = set(range(110, 190))
    paths = Paths([(40, 200, 2.0, 0.0, 60, (220, 40, 40)), (600, 200, -2.0, 0.0, 60, (40, 40, 220))],
                  hidden={0: hidden, 1: hidden})
    frames = np.arange(0, 300, 10)
    dets, on = run(paths, frames, mode="motion")
    df = on.to_pandas()
    assert df[TK.COL_TRACK_ID].nunique() == 4  # Deep SORT: two fragments each
    assert df[TK.COL_OBJECT_ID].nunique() == 2
    # each object holds the boxes of one true instance only (no swap at the crossing)
    purity = df.groupby(TK.COL_OBJECT_ID)[TK.COL_INSTANCE_ID].nunique()
    assert (purity == 1).all(), df.groupby(TK.COL_OBJECT_ID)[TK.COL_INSTANCE_ID].unique()


def test_stitching_never_merges_fragments_that_share_a_frame():
    rng = np.random.default_rng(5)
    fragments = []
    for _ in range(60):  # random short fragments of one class with near-identical look and motion
        start = int(rng.integers(0, 40))
        frames = np.arange(start, start + int(rng.integers(1, 8)))
        x = rng.uniform(100, 500) + 3.0 * (frames - start)
        boxes = np.stack([x, np.full_like(x, 150.0), x + 60, np.full_like(x, 200.0)], axis=1)
        fragments.append(Fragment(frames, boxes, 0, np.ones(8) + rng.normal(0, 0.01, 8)))
    params = StitchParams(max_center_error=50.0, center_error_per_s=50.0, max_log_scale=5.0,
                          max_appearance_distance=1.0, max_gap_s=20.0)  # gates wide open
    objects = stitch(fragments, params)
    assert len(set(objects.tolist())) < len(fragments)  # it did link
    for o in set(objects.tolist()):
        members = [fragments[i] for i in np.flatnonzero(objects == o)]
        seen = np.concatenate([m.frames for m in members])
        assert len(seen) == len(set(seen.tolist())), f"object {o} has two fragments in one frame"


def test_stitching_objects_are_numbered_by_first_frame():
    a = Fragment(np.arange(5, 8), np.array([[0, 0, 10, 10]] * 3, float), 0, np.ones(4))
    b = Fragment(np.arange(0, 3), np.array([[300, 0, 310, 10]] * 3, float), 0, -np.ones(4))
    assert stitch([a, b]).tolist() == [1, 0]


def test_oracle_groups_by_majority_instance_and_leaves_false_positives_alone():
    obj = stitch_by_identity([np.array([4, 4, -1]), np.array([-1, -1]), np.array([4]), np.array([2])], [0, 1, 5, 2])
    assert obj.tolist() == [0, 1, 0, 2]


def test_tracks_subsampled_from_a_higher_rate_land_exactly_on_the_model_frames():
    # a car moving fast at 30 fps source; model frames every 10 source frames, tracking every 10/3
    paths = Paths([(40, 200, 1.5, 0.3, 50, (200, 30, 30)), (500, 150, -1.0, 0.0, 40, (30, 200, 30))])
    model_frames = np.arange(0, 200, 10)
    from stages.frames import tracking_series

    series, _, sampled = tracking_series(model_frames, model_frames * 100 // 3, 3)
    assert len(series) == 3 * (len(model_frames) - 1) + 1
    np.testing.assert_array_equal(series[::3], model_frames)
    np.testing.assert_array_equal(sampled[::3], np.arange(len(model_frames)))
    assert (sampled[1::3] == -1).all() and series[1:4].tolist() == [3, 7, 10]
    dets, tracks = run(paths, series, keep_every=3, fps=9.0)
    df = tracks.to_pandas()
    assert df[TK.COL_FRAME].between(0, len(model_frames) - 1).all()
    assert dets.to_pandas()[TK.COL_FRAME].max() == len(model_frames) - 1
    for _, r in df.iterrows():  # each box is the exact truth box at that model frame's source frame
        truth = {i: b for i, *b in paths.boxes_at(int(model_frames[r[TK.COL_FRAME]]))}
        np.testing.assert_allclose(r[list(TK.BOX_COLUMNS)].to_numpy(float), truth[r[TK.COL_INSTANCE_ID]],
                                   atol=1e-3)
    assert df[TK.COL_OBJECT_ID].nunique() == 2 and df[TK.COL_TRACK_ID].nunique() == 2


def test_tracking_and_stitching_never_read_instance_ids():
    # a noisy sequence with misses: identical tables when the instance ids are scrubbed
    rng = np.random.default_rng(1)
    objects = [(rng.uniform(0, W), rng.uniform(120, 260), rng.normal(0, 1.5), rng.normal(0, 0.2),
                rng.uniform(25, 90), tuple(int(c) for c in rng.integers(0, 256, 3))) for _ in range(8)]
    paths = Paths(objects, hidden={i: set(range(60 + 20 * i, 120 + 20 * i)) for i in range(8)})
    noisy = SimDetectorParams(min_visible=0.0, fp_rate=0.5)
    frames = np.arange(0, 300, 10)
    for mode in ("motion", "off"):
        _, plain = run(paths, frames, mode=mode, detector_params=noisy)
        _, scrubbed = run(paths, frames, mode=mode, detector_params=noisy, scrub=True)
        keep = [c for c in plain.column_names if c != TK.COL_INSTANCE_ID]
        assert plain.num_rows > 50
        assert plain.select(keep).equals(scrubbed.select(keep)), mode


def test_rate_defaults_keep_the_3fps_tuning_and_scale_durations():
    assert TracksParams().tracker(3.0) == TrackerParams()
    d9, d30 = rate_defaults(9.0), rate_defaults(30.0)
    assert d9["max_age"] == 18 and d30["max_age"] == 60
    assert d30["n_init"] == 3 and d30["max_iou_distance"] == 0.7
    assert d30["std_weight_position"] == pytest.approx(1 / 20) and d30["std_weight_velocity"] == pytest.approx(1 / 160)
    assert 1 / 20 < d9["std_weight_position"] < 0.2 and 1 / 160 < d9["std_weight_velocity"] < 0.1
    assert TracksParams(max_age=4).tracker(30.0).max_age == 4  # an explicit value wins


def _hits(params, frames, n_objects=40):
    paths = Paths([(320, 180, 0.0, 0.0, 60, (0, 0, 0))] * n_objects)
    det = SimDetector(paths, "seq_000001", (W, H), (W, H), params, source_fps=30.0)
    # detection probability of these boxes is p_max * 1 / (1 + (10/60)^2) ~ 0.70 with p_max 0.72
    hits = np.zeros((len(frames), n_objects), bool)
    for k, f in enumerate(frames):
        ids = det.detect_frame(int(f)).instance_ids
        hits[k, ids[ids >= 0]] = True
    return hits


def test_sim_misses_are_correlated_in_time_with_the_same_hit_rate():
    base = dict(p_max=0.72, min_visible=0.0, fp_rate=0.0, jitter=0.0, jitter_per_m=0.0)
    frames = np.arange(0, 3000, 3)  # 100 s at 10 fps
    p = 0.72 / (1 + (10 / 60) ** 2)
    indep = _hits(SimDetectorParams(miss_correlation_s=0.0, **base), frames)
    corr = _hits(SimDetectorParams(miss_correlation_s=1.0, **base), frames)

    def lag1(h):  # P(miss at t+1 | miss at t)
        miss = ~h
        return (miss[1:] & miss[:-1]).sum() / miss[:-1].sum()

    assert abs(indep.mean() - p) < 0.02 and abs(corr.mean() - p) < 0.04, (indep.mean(), corr.mean(), p)
    assert abs(lag1(indep) - (1 - p)) < 0.03  # independent: the next frame does not care
    assert lag1(corr) > 0.75  # exp(-0.1 s / 1 s) = 0.90 correlation of the latent at 10 fps
    # reproducible per frame, whatever the order of the calls
    again = _hits(SimDetectorParams(miss_correlation_s=1.0, **base), frames[::-1])[::-1]
    np.testing.assert_array_equal(corr, again)
