"""Deep SORT's multi-target tracker: track life cycle over one clip.

Per step (one sampled frame): predict every track with the Kalman filter;
match confirmed tracks by a cascade over time since their last detection,
with cost = smallest cosine distance between the detection's appearance
feature and the track's gallery (last ``nn_budget`` features), gated by the
Mahalanobis distance (chi2inv95(4) = 9.4877); then match unconfirmed tracks
and tracks missed for exactly one step to the remaining detections by IoU
(cost 1 - IoU <= max_iou_distance); start a tentative track for every
detection still unmatched.  A tentative track is deleted on its first miss
and confirmed after ``n_init`` consecutive hits; a confirmed one is deleted
after ``max_age`` missed steps.

Additions to Wojke et al., both switchable: ``class_aware`` forbids matching a
detection to a track of another Thing class; ``n_init = 1`` confirms on
creation (the original needs a second hit whatever n_init says).

Tracking rate.  By default the pipeline tracks at the *sampled* rate (frames
stage, 3 fps) because every downstream consumer (graphs, interventions) lives
at that rate and detection at 30 fps would cost 10x (the `tracks` param
``track_fps`` tracks at a higher rate and keeps the sampled frames).  One step
is then 10 video frames, so the 30 fps defaults are retuned (TrackerParams):
  - max_age 30 steps would be 10 s of coasting on a constant-velocity guess
    through ego-motion; 6 steps = 2 s, about Deep SORT's intended 1 s plus
    room for an occlusion behind a passing car.
  - n_init 3 steps would hide a new object for 1 s; 2 steps (0.67 s) still
    removes most one-off false positives, and since the output is written
    offline the tentative frames are back-filled once a track is confirmed.
  - max_iou_distance 0.7 (IoU >= 0.3) would rarely confirm a new track: a
    tentative track has no velocity yet and at 3 fps a box moves by a large
    fraction of its size between samples (ego-motion expands near boxes);
    0.9 (IoU >= 0.1) raised SynthHDD MOTA from 0.28 to 0.43 on the harder
    session, identity switches unchanged.  Class gating keeps it safe.
  - process noise: see kalman.KalmanParams.

Other rates (`tracks` param ``track_fps``, see stages/tracks.py) take their
defaults from :func:`rate_defaults`, which keeps the durations, not the step
counts:
  rate     max_age  n_init  max_iou_distance  std_weight_position  velocity
  3 fps      6        2         0.9               0.2                0.1
  9 fps     18        3         0.7               0.097              0.024
  30 fps    60        3         0.7               0.05 (1/20)        0.00625 (1/160)
max_age is 2 s of steps at every rate; n_init and max_iou_distance return to
Deep SORT's values from 9 fps on (a box moves a third as far per step as at 3
fps); the process noise weights are interpolated log-linearly in the rate
between the 3 fps values above and Deep SORT's 30 fps ones (clamped outside).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.perception.deepsort import matching
from stages.perception.deepsort.kalman import KalmanFilter, KalmanParams, xyxy_to_xyah

TENTATIVE, CONFIRMED, DELETED = 1, 2, 3


@dataclass(frozen=True)
class TrackerParams:
    max_cosine_distance: float = 0.2  # Deep SORT default
    nn_budget: int = 100  # Deep SORT default: gallery size per track
    max_iou_distance: float = 0.9  # Deep SORT: 0.7 at 30 fps; see module doc
    max_age: int = 6  # steps at the sampled rate (30 at 30 fps in Deep SORT); see module doc
    n_init: int = 2  # steps (3 at 30 fps in Deep SORT); see module doc
    class_aware: bool = True
    kalman: KalmanParams = KalmanParams()

    def __post_init__(self) -> None:
        if self.max_age < 1 or self.n_init < 1 or self.nn_budget < 1:
            raise ValueError(f"tracker: max_age, n_init and nn_budget must be >= 1, got {self}")


_RATE_LOW, _RATE_HIGH = 3.0, 30.0  # the two rates whose Kalman weights are known (module doc)
_KALMAN_LOW = (0.2, 0.1)  # std_weight_position, std_weight_velocity picked at 3 fps
_KALMAN_HIGH = (1.0 / 20, 1.0 / 160)  # Deep SORT's at 30 fps
MAX_AGE_S = 2.0  # coasting time before a confirmed track is deleted, at every rate


def rate_defaults(fps: float) -> dict:
    """Tracker defaults for a tracking rate in frames per second (table in the module doc)."""
    if not fps > 0:
        raise ValueError(f"tracker: tracking rate must be > 0 fps, got {fps}")
    u = float(np.clip(np.log(fps / _RATE_LOW) / np.log(_RATE_HIGH / _RATE_LOW), 0.0, 1.0))
    wp, wv = (lo * (hi / lo) ** u for lo, hi in zip(_KALMAN_LOW, _KALMAN_HIGH))
    slow = fps < 9.0 - 1e-9
    return {
        "max_age": max(1, int(round(MAX_AGE_S * fps))),
        "n_init": 2 if slow else 3,
        "max_iou_distance": 0.9 if slow else 0.7,
        "std_weight_position": float(wp),
        "std_weight_velocity": float(wv),
    }


@dataclass
class Track:
    track_id: int  # internal id (every track started, gaps for dropped ones)
    mean: np.ndarray  # (8,) Kalman state
    cov: np.ndarray  # (8, 8)
    class_id: int
    first_frame: int
    state: int = TENTATIVE
    hits: int = 1
    age: int = 1
    time_since_update: int = 0
    gallery: list = field(default_factory=list)  # features usable for matching (confirmed tracks)
    pending: list = field(default_factory=list)  # features gathered while tentative
    ever_confirmed: bool = False
    history: list = field(default_factory=list)  # (frame, det_index, confirmed at that frame)


@dataclass(frozen=True)
class Assignment:
    frame: int
    det_index: int
    track_id: int
    confirmed: bool


class Tracker:
    """Run ``step`` once per frame in order, then ``finish`` for the tracks to write."""

    def __init__(self, params: TrackerParams = TrackerParams()) -> None:
        self.params = params
        self.kf = KalmanFilter(params.kalman)
        self.tracks: list[Track] = []
        self.finished: list[Track] = []
        self._next_id = 0

    def step(self, frame: int, boxes: np.ndarray, class_ids: np.ndarray, features: np.ndarray) -> list[Assignment]:
        """Advance one frame.  boxes (N, 4) xyxy px, class_ids (N,), features (N, D).

        Returns one Assignment per detection that ended up in a track this step
        (matched, or the start of a new tentative track).
        """
        boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
        class_ids = np.asarray(class_ids).reshape(-1)
        features = np.asarray(features, dtype=float)
        dim = features.shape[-1] if features.ndim == 2 else max(features.size // max(len(boxes), 1), 1)
        features = features.reshape(len(boxes), dim)  # (N, D); a (0,) array is fine for N = 0
        for t in self.tracks:
            t.mean, t.cov = self.kf.predict(t.mean, t.cov)
            t.age += 1
            t.time_since_update += 1
        measurements = xyxy_to_xyah(boxes)  # (N, 4)

        matches, unmatched_tracks, unmatched_dets = self._match(boxes, class_ids, features, measurements)
        out = []
        for k, d in matches:
            t = self.tracks[k]
            t.mean, t.cov = self.kf.update(t.mean, t.cov, measurements[d])
            t.hits += 1
            t.time_since_update = 0
            t.pending.append(features[d])
            if t.state == TENTATIVE and t.hits >= self.params.n_init:
                t.state = CONFIRMED
            t.history.append((frame, d, t.state == CONFIRMED))
            out.append(Assignment(frame, d, t.track_id, t.state == CONFIRMED))
        for k in unmatched_tracks:
            t = self.tracks[k]
            if t.state == TENTATIVE or t.time_since_update > self.params.max_age:
                t.state = DELETED
        for d in unmatched_dets:
            t = self._initiate(frame, d, measurements[d], int(class_ids[d]), features[d])
            out.append(Assignment(frame, d, t.track_id, t.state == CONFIRMED))

        alive = []
        for t in self.tracks:
            if t.state == CONFIRMED:
                t.ever_confirmed = True
                # Deep SORT feeds the appearance gallery from confirmed tracks only.
                t.gallery = (t.gallery + t.pending)[-self.params.nn_budget :]
                t.pending = []
            (self.finished if t.state == DELETED else alive).append(t)
        self.tracks = alive
        return out

    def finish(self) -> list[Track]:
        """Every track that was ever confirmed, in order of first appearance."""
        done = self.finished + self.tracks
        for t in done:
            t.ever_confirmed = t.ever_confirmed or t.state == CONFIRMED
        return sorted((t for t in done if t.ever_confirmed), key=lambda t: (t.first_frame, t.track_id))

    # -- internals -------------------------------------------------------------

    def _initiate(self, frame: int, d: int, measurement: np.ndarray, class_id: int, feature: np.ndarray) -> Track:
        mean, cov = self.kf.initiate(measurement)
        t = Track(self._next_id, mean, cov, class_id, first_frame=frame)
        if self.params.n_init <= 1:
            t.state = CONFIRMED
        t.pending.append(feature)
        t.history.append((frame, d, t.state == CONFIRMED))
        self._next_id += 1
        self.tracks.append(t)
        return t

    def _class_gate(self, cost: np.ndarray, track_idx, det_idx, class_ids) -> np.ndarray:
        if self.params.class_aware:
            t_cls = np.array([self.tracks[k].class_id for k in track_idx])[:, None]
            cost[t_cls != class_ids[list(det_idx)][None, :]] = matching.GATED
        return cost

    def _match(self, boxes, class_ids, features, measurements):
        p = self.params
        tracks = self.tracks

        def appearance_cost(track_idx, det_idx):
            cost = np.empty((len(track_idx), len(det_idx)))
            for row, k in enumerate(track_idx):
                gallery = tracks[k].gallery or tracks[k].pending
                cost[row] = matching.cosine_distance(np.asarray(gallery), features[list(det_idx)])
            cost = matching.gate_cost_matrix(self.kf, cost, tracks, measurements, track_idx, det_idx)
            return self._class_gate(cost, track_idx, det_idx, class_ids)

        def iou_cost(track_idx, det_idx):
            cost = np.empty((len(track_idx), len(det_idx)))
            for row, k in enumerate(track_idx):
                if tracks[k].time_since_update > 1:
                    cost[row] = matching.GATED
                    continue
                predicted = _xyah_box(tracks[k].mean[:4])
                cost[row] = 1.0 - matching.iou_xyxy(predicted, boxes[list(det_idx)])
            return self._class_gate(cost, track_idx, det_idx, class_ids)

        confirmed = [i for i, t in enumerate(tracks) if t.state == CONFIRMED]
        unconfirmed = [i for i, t in enumerate(tracks) if t.state != CONFIRMED]
        all_dets = list(range(len(boxes)))
        matches_a, unmatched_a, unmatched_dets = matching.matching_cascade(
            appearance_cost, p.max_cosine_distance, p.max_age, tracks, confirmed, all_dets
        )
        iou_candidates = unconfirmed + [k for k in unmatched_a if tracks[k].time_since_update == 1]
        unmatched_a = [k for k in unmatched_a if tracks[k].time_since_update != 1]
        matches_b, unmatched_b, unmatched_dets = matching.min_cost_matching(
            iou_cost, p.max_iou_distance, iou_candidates, unmatched_dets
        )
        return matches_a + matches_b, unmatched_a + unmatched_b, unmatched_dets


def _xyah_box(xyah: np.ndarray) -> np.ndarray:
    x, y, a, h = xyah
    w = a * h
    return np.array([x - w / 2, y - h / 2, x + w / 2, y + h / 2])
