"""`tracks` stage: Thing detection + Deep SORT tracking of one clip.

Reads the `frames` artifact (RGB_PERCEPTION and the index), detects Things in
every sampled frame with the catalog's backend (`sim`: SynthHDD truth through
a noise model; `torchvision`: Mask R-CNN), embeds each box (`hist` or `cnn`)
and tracks at the sampled rate (3 fps by default; see
stages.perception.deepsort.tracker for why and for the retuned defaults).

Output (schemas.tracks): DETECTIONS_TABLE with every kept detection and
TRACKS_TABLE with the detections of tracks that were confirmed at some point,
all their frames included; boxes are the detector's, in perception px.  Track
ids are renumbered 0..n-1 per clip in order of first appearance.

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
from schemas import frames as fs
from schemas import tracks as ts
from schemas.labelspace import THING_CLASSES
from stages.perception import detection
from stages.perception.deepsort.embedders import EmbedderParams, build_embedder
from stages.perception.deepsort.kalman import KalmanParams
from stages.perception.deepsort.tracker import Tracker, TrackerParams

_SIM = detection.SimDetectorParams()
_TV = detection.TorchvisionDetectorParams()
_TRK = TrackerParams()
_KF = KalmanParams()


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
    # Deep SORT (TrackerParams / KalmanParams; defaults retuned for 3 fps)
    max_cosine_distance: float = _TRK.max_cosine_distance
    nn_budget: int = _TRK.nn_budget
    max_iou_distance: float = _TRK.max_iou_distance
    max_age: int = _TRK.max_age
    n_init: int = _TRK.n_init
    class_aware: bool = _TRK.class_aware
    std_weight_position: float = _KF.std_weight_position
    std_weight_velocity: float = _KF.std_weight_velocity
    std_weight_measurement: float = _KF.std_weight_measurement

    def content_paths(self, backend: str | None) -> dict[str, str]:
        """The torch hub COCO file the torchvision backend loads when `weights` is unset."""
        if backend == "torchvision" and not self.weights and self.backbone in (None, "resnet50"):
            path = detection.hub_weights_path(self.arch)
            return {"weights@hub": path} if os.path.isfile(path) else {}
        return {}

    def tracker(self) -> TrackerParams:
        kalman = KalmanParams(self.std_weight_position, self.std_weight_velocity, self.std_weight_measurement)
        return TrackerParams(
            self.max_cosine_distance, self.nn_budget, self.max_iou_distance, self.max_age, self.n_init,
            self.class_aware, kalman,
        )

    def sim(self) -> detection.SimDetectorParams:
        return detection.SimDetectorParams(
            seed=self.sim_seed, p_max=self.sim_p_max, min_visible=self.sim_min_visible,
            range_half_m=self.sim_range_half_m, min_height_px=self.sim_min_height_px, jitter=self.sim_jitter,
            jitter_per_m=self.sim_jitter_per_m, fp_rate=self.sim_fp_rate,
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
        gt_dir = (ctx.clip.meta or {}).get("ground_truth_dir") if ctx.clip else None
        if not gt_dir:
            raise ValueError(
                f"tracks: clip {ctx.clip.clip_id if ctx.clip else '?'} has no ground_truth_dir in its meta; "
                "the 'sim' backend needs a SynthHDD source (use backend 'torchvision' for real video)"
            )
        from stages.synth.truth import SessionTruth

        return detection.SimDetector(
            SessionTruth.load(gt_dir), ctx.clip.clip_id, tuple(attrs[fs.ATTR_SOURCE_SIZE]),
            tuple(attrs[fs.ATTR_PERCEPTION_SIZE]), p.sim(), p.score_threshold, p.top_k,
        )
    if backend == "torchvision":
        return detection.TorchvisionDetector(p.torchvision(), ctx.device, p.score_threshold, p.top_k)
    raise ValueError(f"tracks: unknown backend {backend!r}; expected one of {detection.DETECTION_BACKENDS}")


def track_clip(detector, embedder, images, source_frames, tracker_params: TrackerParams, batch_size: int):
    """Detect and track every frame.  images: (F, H, W, 3) uint8 array-like (may be lazy zarr).

    Returns (detections table, tracks table) as pyarrow Tables (schemas.tracks).
    """
    n_frames = len(source_frames)
    tracker = Tracker(tracker_params)
    per_frame: list[detection.FrameDetections] = []
    for s in range(0, n_frames, batch_size):
        batch = np.asarray(images[s : s + batch_size])  # (b, H, W, 3) uint8
        for i, dets in enumerate(detector.detect(batch, source_frames[s : s + batch_size])):
            frame = s + i
            per_frame.append(dets)
            features = embedder(batch[i], dets.boxes)  # (N, D)
            tracker.step(frame, dets.boxes, dets.class_ids, features)
    return _tables(per_frame, tracker.finish())


def _concat(per_frame, attr: str) -> np.ndarray:
    parts = [getattr(d, attr) for d in per_frame] or [getattr(detection.FrameDetections.empty(), attr)]
    return np.concatenate(parts)


def _tables(per_frame, tracks) -> tuple[pa.Table, pa.Table]:
    """Build DETECTIONS_TABLE and TRACKS_TABLE from per-frame detections and finished tracks."""
    counts = np.array([len(d) for d in per_frame], dtype=np.int64)
    offsets = np.r_[0, np.cumsum(counts)]  # flat row of (frame f, det d) = offsets[f] + d
    boxes = _concat(per_frame, "boxes").reshape(-1, 4)
    class_ids = _concat(per_frame, "class_ids").astype(np.int8)
    det_track = np.full(len(class_ids), ts.NO_TRACK, np.int64)

    hist = [(f, new_id, d, c, f - t.first_frame) for new_id, t in enumerate(tracks) for f, d, c in t.history]
    hist.sort(key=lambda r: (r[0], r[1]))  # by frame, then track id
    h = np.array(hist, dtype=np.int64).reshape(-1, 5)
    flat = offsets[h[:, 0]] + h[:, 2] if len(h) else np.zeros(0, np.int64)
    det_track[flat] = h[:, 1]

    names = np.array(THING_CLASSES)
    common = {
        ts.COL_CLASS: names[class_ids].astype(str) if len(class_ids) else np.zeros(0, str),
        ts.COL_CLASS_ID: class_ids,
        ts.COL_SCORE: _concat(per_frame, "scores").astype(np.float32),
        **{c: boxes[:, i].astype(np.float32) for i, c in enumerate(ts.BOX_COLUMNS)},
        ts.COL_INSTANCE_ID: _concat(per_frame, "instance_ids").astype(np.int64),
    }
    dets_tbl = pa.table(
        {
            ts.COL_FRAME: np.repeat(np.arange(len(per_frame), dtype=np.int32), counts),
            ts.COL_DET_INDEX: (np.arange(len(class_ids)) - np.repeat(offsets[:-1], counts)).astype(np.int32),
            **common,
            ts.COL_TRACK_ID: det_track,
        },
        schema=ts.DETECTIONS_SCHEMA,
    )
    tracks_tbl = pa.table(
        {
            ts.COL_FRAME: h[:, 0].astype(np.int32),
            ts.COL_TRACK_ID: h[:, 1],
            **{k: v[flat] for k, v in common.items()},
            ts.COL_CONFIRMED: h[:, 3].astype(bool),
            ts.COL_AGE: h[:, 4].astype(np.int32),
            ts.COL_DET_INDEX: h[:, 2].astype(np.int32),
        },
        schema=ts.TRACKS_SCHEMA,
    )
    return dets_tbl, tracks_tbl


def run(ctx: StageContext) -> dict:
    p: TracksParams = ctx.params
    reader = ctx.inputs["frames"]
    attrs = dict(reader.attrs())
    images = reader.array(fs.RGB_PERCEPTION)  # (F, H, W, 3) uint8, lazy
    index = reader.table(fs.INDEX_TABLE, columns=[fs.COL_SAMPLED_IDX, fs.COL_SOURCE_FRAME])
    sampled = index.column(fs.COL_SAMPLED_IDX).to_numpy()
    source_frames = index.column(fs.COL_SOURCE_FRAME).to_numpy()
    clip = ctx.clip.clip_id if ctx.clip else "?"
    if len(sampled) != images.shape[0] or not np.array_equal(sampled, np.arange(len(sampled))):
        raise ValueError(
            f"tracks: clip {clip}: frames index has {len(sampled)} rows (sampled_idx 0..F-1 expected) "
            f"but {fs.RGB_PERCEPTION} has {images.shape[0]} frames"
        )
    detector = build_detector(ctx, attrs)
    embedder = build_embedder(p.embedder_params(), ctx.device)
    dets, tracks = track_clip(detector, embedder, images, source_frames, p.tracker(), max(1, p.batch_size))
    ctx.out.write_table(ts.DETECTIONS_TABLE, dets, schema=ts.DETECTIONS_SCHEMA)
    ctx.out.write_table(ts.TRACKS_TABLE, tracks, schema=ts.TRACKS_SCHEMA)
    counts = np.bincount(dets.column(ts.COL_FRAME).to_numpy(), minlength=int(images.shape[0])).astype(np.int32)
    ctx.out.write_array(ts.NUM_DETECTIONS, counts)  # (F,)
    ctx.out.set_attrs(
        **{
            ts.ATTR_PERCEPTION_SIZE: list(attrs[fs.ATTR_PERCEPTION_SIZE]),
            ts.ATTR_SOURCE_SIZE: list(attrs[fs.ATTR_SOURCE_SIZE]),
            ts.ATTR_FPS: attrs.get(fs.ATTR_FPS),
            ts.ATTR_BACKEND: ctx.backend or "sim",
            ts.ATTR_EMBEDDER: p.embedder,
            ts.ATTR_NUM_FRAMES: int(images.shape[0]),
        }
    )
    n_tracks = len(set(tracks.column(ts.COL_TRACK_ID).to_pylist()))
    return {"frames": int(images.shape[0]), "detections": dets.num_rows, "track_rows": tracks.num_rows, "tracks": n_tracks}


STAGE = Stage(
    name="tracks",
    run=run,
    version="1",
    inputs=("frames",),
    params=TracksParams,
    backends=detection.DETECTION_BACKENDS,
    schema_version=ts.SCHEMA_VERSION,
    gpu=True,
    description="Thing detection (sim / Mask R-CNN) + Deep SORT tracks at the sampled rate",
)
