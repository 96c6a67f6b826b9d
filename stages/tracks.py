"""`tracks` stage: Thing detection + Deep SORT tracking + stitching of one clip.

Reads the `frames` artifact, detects Things with the catalog's backend (`sim`:
SynthHDD truth through a noise model; `torchvision`: Mask R-CNN), embeds each
box (`hist` or `cnn`) and tracks them with Deep SORT.

Tracking rate.  With ``track_fps`` unset, tracking runs on the model's sampled
frames (RGB_PERCEPTION, 3 fps by default).  With ``track_fps`` set, it runs on
the frames artifact's tracking series (RGB_TRACK, written by the frames stage
when its own ``track_fps`` is set to the same value; m tracking frames per model
frame, m = round(track_fps / fps)), and the tables keep only the model's frames
(every m-th), so downstream stages see the same frame numbering at any rate.
Detection then runs on m times the frames: free for `sim`, m times the
detector's cost for `torchvision`.  Deep SORT's step-counted parameters follow
the rate (stages.perception.deepsort.tracker.rate_defaults) unless set here.

Stitching.  After tracking, ``stitch: motion`` links fragments that are one
object (stages.perception.deepsort.stitching), ``off`` keeps one object per
track, ``oracle_identity`` groups tracks by their true instance (SynthHDD
benchmark only: it reads ground truth; the other modes never do).

Output (schemas.tracks): DETECTIONS_TABLE with every kept detection and
TRACKS_TABLE with the detections of tracks that were confirmed at some point,
all their frames included, each with its object id; boxes are the detector's,
in perception px.  Track and object ids are renumbered 0..n-1 per clip in order
of first appearance.

Frames are read in chunks of ``batch_size`` (the Zarr array stays lazy), so a
long clip never sits in memory.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pyarrow as pa

from pipeline.stage import Stage, StageContext, content_path, execution_knob
from schemas import frames as FR
from schemas import tracks as TK
from schemas.labelspace import THING_CLASSES
from stages.perception import detection
from stages.perception.deepsort.embedders import EmbedderParams, build_embedder
from stages.perception.deepsort.kalman import KalmanParams
from stages.perception.deepsort.stitching import Fragment, StitchParams, stitch, stitch_by_identity
from stages.perception.deepsort.tracker import Tracker, TrackerParams, rate_defaults

_SIM = detection.SimDetectorParams()
_TV = detection.TorchvisionDetectorParams()
_TRK = TrackerParams()
_KF = KalmanParams()
_STITCH = StitchParams()


@dataclass(frozen=True)
class TracksParams:
    # detection (both backends)
    score_threshold: float = 0.5
    top_k: int = 50  # per frame; graphs keeps its own top 20 of these
    batch_size: int = execution_knob(4, "batch")  # frames per detector call
    # sim backend (stages.perception.detection.SimDetectorParams)
    sim_seed: int = _SIM.seed
    sim_p_max: float = _SIM.p_max
    sim_min_visible: float = _SIM.min_visible
    sim_range_half_m: float = _SIM.range_half_m
    sim_min_height_px: float = _SIM.min_height_px
    sim_jitter: float = _SIM.jitter
    sim_jitter_per_m: float = _SIM.jitter_per_m
    sim_fp_rate: float = _SIM.fp_rate
    # torchvision backend (TorchvisionDetectorParams)
    arch: str = _TV.arch
    backbone: str | None = _TV.backbone
    weights: str | None = content_path(_TV.weights)
    allow_download: bool = _TV.allow_download
    min_size: int = _TV.min_size
    max_size: int = _TV.max_size
    # appearance
    embedder: Literal["hist", "cnn"] = "hist"
    embedder_arch: str = "resnet18"
    embedder_weights: str | None = content_path()
    # tracking rate: None = the frames' sampled rate; else the frames artifact's tracking series,
    # which the frames stage writes with the same `track_fps` (module doc)
    track_fps: float | None = None
    # Deep SORT (TrackerParams / KalmanParams).  None = the default for the tracking rate
    # (stages.perception.deepsort.tracker.rate_defaults: 6 / 2 / 0.9 / 0.2 / 0.1 at 3 fps)
    max_cosine_distance: float = _TRK.max_cosine_distance
    nn_budget: int = _TRK.nn_budget
    max_iou_distance: float | None = None
    max_age: int | None = None
    n_init: int | None = None
    class_aware: bool = _TRK.class_aware
    std_weight_position: float | None = None
    std_weight_velocity: float | None = None
    std_weight_measurement: float = _KF.std_weight_measurement
    # sim detector: correlation time of an object's misses (0 = independent per frame)
    sim_miss_correlation_s: float = _SIM.miss_correlation_s
    # offline stitching of fragments into objects (stages.perception.deepsort.stitching)
    stitch: Literal["motion", "off", "oracle_identity"] = "motion"
    stitch_max_gap_s: float = _STITCH.max_gap_s
    stitch_max_center_error: float = _STITCH.max_center_error
    stitch_center_error_per_s: float = _STITCH.center_error_per_s
    stitch_max_log_scale: float = _STITCH.max_log_scale
    stitch_max_appearance_distance: float = _STITCH.max_appearance_distance

    def content_paths(self, backend: str | None) -> dict[str, str]:
        """The torch hub COCO file the torchvision backend loads when `weights` is unset."""
        if backend == "torchvision" and not self.weights and self.backbone in (None, "resnet50"):
            path = detection.hub_weights_path(self.arch)
            return {"weights@hub": path} if os.path.isfile(path) else {}
        return {}

    def tracker(self, fps: float) -> TrackerParams:
        """Deep SORT's parameters at a tracking rate of `fps`: the explicit ones, else the rate's defaults."""
        d = rate_defaults(fps)
        pick = lambda name: d[name] if getattr(self, name) is None else getattr(self, name)  # noqa: E731
        kalman = KalmanParams(pick("std_weight_position"), pick("std_weight_velocity"), self.std_weight_measurement)
        return TrackerParams(
            self.max_cosine_distance, self.nn_budget, pick("max_iou_distance"), pick("max_age"), pick("n_init"),
            self.class_aware, kalman,
        )

    def stitching(self, fps: float) -> StitchParams:
        return StitchParams(
            max_gap_s=self.stitch_max_gap_s, max_center_error=self.stitch_max_center_error,
            center_error_per_s=self.stitch_center_error_per_s, max_log_scale=self.stitch_max_log_scale,
            max_appearance_distance=self.stitch_max_appearance_distance, fps=fps,
        )

    def sim(self) -> detection.SimDetectorParams:
        return detection.SimDetectorParams(
            seed=self.sim_seed, p_max=self.sim_p_max, min_visible=self.sim_min_visible,
            range_half_m=self.sim_range_half_m, min_height_px=self.sim_min_height_px, jitter=self.sim_jitter,
            jitter_per_m=self.sim_jitter_per_m, fp_rate=self.sim_fp_rate,
            miss_correlation_s=self.sim_miss_correlation_s,
        )

    def torchvision(self) -> detection.TorchvisionDetectorParams:
        return detection.TorchvisionDetectorParams(
            arch=self.arch, backbone=self.backbone, weights=self.weights, allow_download=self.allow_download,
            min_size=self.min_size, max_size=self.max_size, batch_size=self.batch_size,
        )

    def embedder_params(self) -> EmbedderParams:
        return EmbedderParams(kind=self.embedder, cnn_arch=self.embedder_arch, weights=self.embedder_weights)


def build_detector(ctx: StageContext, attrs) -> object:
    p: TracksParams = ctx.params
    backend = ctx.backend or "sim"
    if backend == "sim":
        gt_dir = ctx.clip.meta.ground_truth_dir if ctx.clip and ctx.clip.meta else None
        if not gt_dir:
            raise ValueError(
                f"tracks: clip {ctx.clip.clip_id if ctx.clip else '?'} has no ground_truth_dir in its meta; "
                "the 'sim' backend needs a SynthHDD source (use backend 'torchvision' for real video)"
            )
        from stages.synth.truth import SessionTruth

        return detection.SimDetector(
            SessionTruth.load(gt_dir), ctx.clip.clip_id, tuple(attrs[FR.ATTR_SOURCE_SIZE]),
            tuple(attrs[FR.ATTR_PERCEPTION_SIZE]), p.sim(), p.score_threshold, p.top_k,
            source_fps=float(attrs.get(FR.ATTR_SOURCE_FPS) or 30.0),
        )
    if backend == "torchvision":
        return detection.TorchvisionDetector(p.torchvision(), ctx.device, p.score_threshold, p.top_k)
    raise ValueError(f"tracks: unknown backend {backend!r}; expected one of {detection.DETECTION_BACKENDS}")


@dataclass(frozen=True)
class Stitching:
    """How fragments become objects: ``mode`` motion | off | oracle_identity, and the motion gates."""

    mode: str = "motion"
    params: StitchParams = StitchParams()


def track_clip(detector, embedder, images, source_frames, tracker_params: TrackerParams, batch_size: int,
               keep_every: int = 1, stitching: Stitching = Stitching()):
    """Detect, track and stitch every frame of the tracking series, then keep the model's frames.

    images: (F', H, W, 3) uint8 array-like (may be lazy zarr), the frames at the tracking rate;
    source_frames: (F',) their source frame numbers.  The model's frames are every
    ``keep_every``-th of them (0, m, 2m, ...); the tables hold those frames only, numbered
    0..F-1 (the frames artifact's sampled index).  Returns (detections, tracks) pyarrow Tables.
    """
    n_frames = len(source_frames)
    tracker = Tracker(tracker_params)
    per_frame: list[detection.FrameDetections] = []
    features: list[np.ndarray] = []
    for s in range(0, n_frames, batch_size):
        batch = np.asarray(images[s : s + batch_size])  # (b, H, W, 3) uint8
        for i, dets in enumerate(detector.detect(batch, source_frames[s : s + batch_size])):
            frame = s + i
            per_frame.append(dets)
            feats = embedder(batch[i], dets.boxes)  # (N, D)
            feats = np.asarray(feats, np.float64)
            features.append(feats.reshape(len(dets), -1) if len(dets) else np.zeros((0, 1)))
            tracker.step(frame, dets.boxes, dets.class_ids, feats)
    tracks = tracker.finish()
    objects = _objects(tracks, per_frame, features, stitching)
    return _tables(per_frame, tracks, objects, max(1, int(keep_every)))


def _objects(tracks, per_frame, features, stitching: Stitching) -> np.ndarray:
    """(len(tracks),) object index of each finished track (stitching.mode; see the stitching module)."""
    if stitching.mode == "off" or not tracks:
        return np.arange(len(tracks), dtype=np.int64)
    if stitching.mode == "oracle_identity":
        ids = [np.array([per_frame[f].instance_ids[d] for f, d, _ in t.history]) for t in tracks]
        return stitch_by_identity(ids, [t.first_frame for t in tracks])
    if stitching.mode != "motion":
        raise ValueError(f"tracks: unknown stitch mode {stitching.mode!r}; expected motion, off or oracle_identity")
    fragments = []
    for t in tracks:
        frames = np.array([f for f, _, _ in t.history], np.int64)
        boxes = np.stack([per_frame[f].boxes[d] for f, d, _ in t.history]).astype(np.float64)
        feats = np.stack([features[f][d] for f, d, _ in t.history])
        feats = feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-12)
        fragments.append(Fragment(frames, boxes, int(t.class_id), feats.mean(axis=0)))
    return stitch(fragments, stitching.params)


def _concat(per_frame, attr: str) -> np.ndarray:
    parts = [getattr(d, attr) for d in per_frame] or [getattr(detection.FrameDetections.empty(), attr)]
    return np.concatenate(parts)


def _tables(per_frame, tracks, objects: np.ndarray, keep_every: int = 1) -> tuple[pa.Table, pa.Table]:
    """DETECTIONS_TABLE and TRACKS_TABLE at the model's frames (every keep_every-th tracking frame).

    Tracks with no row at a model frame are dropped; track and object ids are renumbered
    0..n-1 in order of first appearance at the model's frames.
    """
    kept = per_frame[::keep_every]
    counts = np.array([len(d) for d in kept], dtype=np.int64)
    offsets = np.r_[0, np.cumsum(counts)]  # flat row of (model frame f, det d) = offsets[f] + d
    boxes = _concat(kept, "boxes").reshape(-1, 4)
    class_ids = _concat(kept, "class_ids").astype(np.int8)
    det_track = np.full(len(class_ids), TK.NO_TRACK, np.int64)

    rows = [(f // keep_every, k, d, c) for k, t in enumerate(tracks) for f, d, c in t.history if f % keep_every == 0]
    first: dict[int, int] = {}
    for f, k, _, _ in sorted(rows):
        first.setdefault(k, f)
    order = sorted(first, key=lambda k: (first[k], k))  # surviving tracks by first model frame
    new_track = {k: i for i, k in enumerate(order)}
    new_object: dict[int, int] = {}
    for k in order:
        new_object.setdefault(int(objects[k]), len(new_object))
    hist = [(f, new_track[k], d, c, f - first[k], new_object[int(objects[k])]) for f, k, d, c in rows]
    hist.sort(key=lambda r: (r[0], r[1]))  # by frame, then track id
    h = np.array(hist, dtype=np.int64).reshape(-1, 6)
    flat = offsets[h[:, 0]] + h[:, 2] if len(h) else np.zeros(0, np.int64)
    det_track[flat] = h[:, 1]

    names = np.array(THING_CLASSES)
    common = {
        TK.COL_CLASS: names[class_ids].astype(str) if len(class_ids) else np.zeros(0, str),
        TK.COL_CLASS_ID: class_ids,
        TK.COL_SCORE: _concat(kept, "scores").astype(np.float32),
        **{c: boxes[:, i].astype(np.float32) for i, c in enumerate(TK.BOX_COLUMNS)},
        TK.COL_INSTANCE_ID: _concat(kept, "instance_ids").astype(np.int64),
    }
    dets_tbl = pa.table(
        {
            TK.COL_FRAME: np.repeat(np.arange(len(kept), dtype=np.int32), counts),
            TK.COL_DET_INDEX: (np.arange(len(class_ids)) - np.repeat(offsets[:-1], counts)).astype(np.int32),
            **common,
            TK.COL_TRACK_ID: det_track,
        },
        schema=TK.DETECTIONS_SCHEMA,
    )
    tracks_tbl = pa.table(
        {
            TK.COL_FRAME: h[:, 0].astype(np.int32),
            TK.COL_TRACK_ID: h[:, 1],
            **{k: v[flat] for k, v in common.items()},
            TK.COL_CONFIRMED: h[:, 3].astype(bool),
            TK.COL_AGE: h[:, 4].astype(np.int32),
            TK.COL_DET_INDEX: h[:, 2].astype(np.int32),
            TK.COL_OBJECT_ID: h[:, 5],
        },
        schema=TK.TRACKS_SCHEMA,
    )
    return dets_tbl, tracks_tbl


def _tracking_input(p: TracksParams, reader, attrs, n_model: int, clip: str):
    """(images, source frames, step m, rate in fps) of the series this clip is tracked on."""
    fps = float(attrs.get(FR.ATTR_FPS) or 3.0)
    step = FR.track_step(fps, p.track_fps)
    if step == 1:
        index = reader.table(FR.INDEX_TABLE, columns=[FR.COL_SOURCE_FRAME])
        return reader.array(FR.RGB_PERCEPTION), index.column(FR.COL_SOURCE_FRAME).to_numpy(), 1, fps
    have = int(attrs.get(FR.ATTR_TRACK_STEP) or 1)
    if have != step:
        what = f"a tracking series of {have} frames per model frame" if have > 1 else "no tracking series"
        raise ValueError(
            f"tracks: clip {clip}: track_fps {p.track_fps} needs {step} tracking frames per model frame "
            f"({fps * step:g} fps) but its frames artifact has {what}; set the frames param "
            f"track_fps to {p.track_fps} as well"
        )
    images = reader.array(FR.RGB_TRACK)  # (F', H, W, 3) uint8, lazy
    index = reader.table(FR.TRACK_INDEX_TABLE, columns=[FR.COL_SOURCE_FRAME, FR.COL_SAMPLED_IDX])
    sampled = index.column(FR.COL_SAMPLED_IDX).to_numpy()
    expected = np.full((n_model - 1) * step + 1 if n_model else 0, FR.NOT_SAMPLED)
    expected[::step] = np.arange(n_model)
    if images.shape[0] != len(expected) or not np.array_equal(sampled, expected):
        raise ValueError(
            f"tracks: clip {clip}: {FR.TRACK_INDEX_TABLE} does not put model frame k at tracking frame "
            f"k * {step} for the {n_model} model frames ({images.shape[0]} tracking frames)"
        )
    return images, index.column(FR.COL_SOURCE_FRAME).to_numpy(), step, fps * step


def run(ctx: StageContext) -> dict:
    p: TracksParams = ctx.params
    reader = ctx.inputs["frames"]
    attrs = dict(reader.attrs())
    model_images = reader.array(FR.RGB_PERCEPTION)  # (F, H, W, 3) uint8, lazy
    index = reader.table(FR.INDEX_TABLE, columns=[FR.COL_SAMPLED_IDX])
    sampled = index.column(FR.COL_SAMPLED_IDX).to_numpy()
    clip = ctx.clip.clip_id if ctx.clip else "?"
    n_model = int(model_images.shape[0])
    if len(sampled) != n_model or not np.array_equal(sampled, np.arange(len(sampled))):
        raise ValueError(
            f"tracks: clip {clip}: frames index has {len(sampled)} rows (sampled_idx 0..F-1 expected) "
            f"but {FR.RGB_PERCEPTION} has {n_model} frames"
        )
    images, source_frames, step, rate = _tracking_input(p, reader, attrs, n_model, clip)
    detector = build_detector(ctx, attrs)
    embedder = build_embedder(p.embedder_params(), ctx.device)
    stitching = Stitching(p.stitch, p.stitching(rate))
    dets, tracks = track_clip(detector, embedder, images, source_frames, p.tracker(rate), max(1, p.batch_size),
                              keep_every=step, stitching=stitching)
    ctx.out.write_table(TK.DETECTIONS_TABLE, dets, schema=TK.DETECTIONS_SCHEMA)
    ctx.out.write_table(TK.TRACKS_TABLE, tracks, schema=TK.TRACKS_SCHEMA)
    counts = np.bincount(dets.column(TK.COL_FRAME).to_numpy(), minlength=n_model).astype(np.int32)
    ctx.out.write_array(TK.NUM_DETECTIONS, counts)  # (F,)
    ctx.out.set_attrs(
        **{
            TK.ATTR_PERCEPTION_SIZE: list(attrs[FR.ATTR_PERCEPTION_SIZE]),
            TK.ATTR_SOURCE_SIZE: list(attrs[FR.ATTR_SOURCE_SIZE]),
            TK.ATTR_FPS: attrs.get(FR.ATTR_FPS),
            TK.ATTR_TRACK_FPS: rate,
            TK.ATTR_STITCH: p.stitch,
            TK.ATTR_BACKEND: ctx.backend or "sim",
            TK.ATTR_EMBEDDER: p.embedder,
            TK.ATTR_NUM_FRAMES: n_model,
        }
    )
    n_tracks = len(set(tracks.column(TK.COL_TRACK_ID).to_pylist()))
    n_objects = len(set(tracks.column(TK.COL_OBJECT_ID).to_pylist()))
    return {"frames": n_model, "tracking_frames": int(images.shape[0]), "detections": dets.num_rows,
            "track_rows": tracks.num_rows, "tracks": n_tracks, "objects": n_objects}


STAGE = Stage(
    name="tracks",
    run=run,
    version="2",
    inputs=("frames",),
    params=TracksParams,
    backends=detection.DETECTION_BACKENDS,
    schema_version=TK.SCHEMA_VERSION,
    gpu=True,
    description="Thing detection (sim / Mask R-CNN) + Deep SORT tracks + offline stitching into objects",
)
