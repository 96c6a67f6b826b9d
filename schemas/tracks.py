"""`tracks` artifact: per-frame detections and Deep SORT tracks of one clip.

Coordinates are perception pixels (the `frames` artifact's RGB_PERCEPTION,
attr ATTR_PERCEPTION_SIZE); ``frame`` is the sampled index within the clip
(frames.COL_SAMPLED_IDX) at every tracking rate: with a higher rate (the
tracks param ``track_fps``) only the model's frames are written.

TRACKS_TABLE, one row per (frame, track) where a track was matched to a
detection in that frame.  The box is the *detection's* box, not the Kalman
estimate.  Only tracks that were confirmed at some point are written (all of
their rows, including the tentative frames before confirmation: tracking is
offline, so we can back-fill); tracks that died tentative are dropped.
  frame int32, track_id int64 (unique within the clip, >= 0), class string
  (labelspace.THING_CLASSES), class_id int8, score float32, x1,y1,x2,y2 float32,
  instance_id int64 (sim: ground-truth instance of a true positive, -1 for a
  false positive or a real detector), confirmed bool (confirmed at this frame,
  online), age int32 (model frames since the track's first row),
  det_index int32 (row of the detection within its frame in DETECTIONS_TABLE),
  object_id int64 (the object the track is a fragment of after offline stitching,
  0..n-1 per clip in order of first appearance; the tracks of one object never
  share a frame; with stitching off every track is its own object)

DETECTIONS_TABLE, every detection the detector returned (after score threshold
and top-K), one row each:
  frame, det_index, class, class_id, score, x1..y2, instance_id,
  track_id int64 (-1 if not in TRACKS_TABLE)

Zarr array NUM_DETECTIONS (F,) int32: detections per sampled frame (F = the
frames artifact's frame count, so frames with no detection are explicit).

Group attrs: ATTR_* below.
"""
from __future__ import annotations

import pyarrow as pa

from schemas import common as CM

SCHEMA_VERSION = "2"

TRACKS_TABLE = "tracks"
DETECTIONS_TABLE = "detections"

COL_FRAME = CM.COL_FRAME
COL_TRACK_ID = CM.COL_TRACK_ID
COL_CLASS = CM.COL_CLASS
COL_CLASS_ID = "class_id"
COL_SCORE = "score"
COL_X1 = CM.COL_X1
COL_Y1 = CM.COL_Y1
COL_X2 = CM.COL_X2
COL_Y2 = CM.COL_Y2
BOX_COLUMNS = (COL_X1, COL_Y1, COL_X2, COL_Y2)
COL_INSTANCE_ID = CM.COL_INSTANCE_ID
COL_CONFIRMED = "confirmed"
COL_AGE = "age"
COL_DET_INDEX = "det_index"
COL_OBJECT_ID = "object_id"

NO_INSTANCE = -1  # instance_id of a false positive / real detector
NO_TRACK = -1  # track_id of a detection not in any written track

TRACKS_SCHEMA = pa.schema(
    [
        (COL_FRAME, pa.int32()),
        (COL_TRACK_ID, pa.int64()),
        (COL_CLASS, pa.string()),
        (COL_CLASS_ID, pa.int8()),
        (COL_SCORE, pa.float32()),
        (COL_X1, pa.float32()),
        (COL_Y1, pa.float32()),
        (COL_X2, pa.float32()),
        (COL_Y2, pa.float32()),
        (COL_INSTANCE_ID, pa.int64()),
        (COL_CONFIRMED, pa.bool_()),
        (COL_AGE, pa.int32()),
        (COL_DET_INDEX, pa.int32()),
        (COL_OBJECT_ID, pa.int64()),
    ]
)

DETECTIONS_SCHEMA = pa.schema(
    [
        (COL_FRAME, pa.int32()),
        (COL_DET_INDEX, pa.int32()),
        (COL_CLASS, pa.string()),
        (COL_CLASS_ID, pa.int8()),
        (COL_SCORE, pa.float32()),
        (COL_X1, pa.float32()),
        (COL_Y1, pa.float32()),
        (COL_X2, pa.float32()),
        (COL_Y2, pa.float32()),
        (COL_INSTANCE_ID, pa.int64()),
        (COL_TRACK_ID, pa.int64()),
    ]
)

NUM_DETECTIONS = "num_detections"

ATTR_PERCEPTION_SIZE = "perception_size"  # [W, H] of the boxes' pixel frame
ATTR_SOURCE_SIZE = "source_size"  # [W, H]: scale boxes by source/perception for source px
ATTR_FPS = "fps"  # the frames' sampling rate (the rate of the tables' frames)
ATTR_TRACK_FPS = "track_fps"  # the rate Deep SORT ran at (fps, or fps * m with a tracking series)
ATTR_STITCH = "stitch"  # stitching mode (motion / off / oracle_identity)
ATTR_BACKEND = "backend"  # detection backend (sim / torchvision)
ATTR_EMBEDDER = "embedder"  # appearance embedder (hist / cnn)
ATTR_NUM_FRAMES = "num_frames"  # F of the frames artifact (frames with no rows exist)
