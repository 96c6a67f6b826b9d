"""`score` artifact: the analysts' `risk_scores` table and the per-window predictions.

RISK_SCORES_TABLE — one row per (window, tracklet present in the window, method).
SPEC 4 columns first, then documented extras:

  session string, clip_id string, window_end_frame int64 (source frame),
  timestamp_ms int64, track_id int64, class string (labelspace.THING_CLASSES),
  x1, y1, x2, y2 float32 — the tracklet's box in SOURCE-video pixels at the last
      frame of the window in which the tracklet appears,
  go_baseline float32 — P(go) with no intervention (same for every row of a window),
  go_removed float32 — P(go) with this tracklet removed (a model output; the same
      for every method),
  risk_score float32 — the method's score, higher = more risky:
      causation: = go_removed (paper §6.4);
      correlation: the Ego-Thing attention the object sends to ego, mean over
          the frames of the window where it is a valid node;
      random: a uniform draw in [0, 1) seeded by sha256(clip_id, window_end_frame),
  delta float32 — go_removed − go_baseline,
  rank int32 — 1 = most risky within (window, method); ties broken by track id,
  method string — causation / correlation / random,
  model_fingerprint string — the `train` artifact's fingerprint,
  code_version string — package version (+ git describe when available).
Extras:
  window_end_idx int32 (sampled idx in the clip), split string (train/test1 or
  "" when unlabelled), test2 bool, predicted_stop bool (go_baseline < 0.5),
  attention float32 (the correlation score, on every row), frames_present int16
  (frames of the window in which the tracklet is a node), last_frame_idx int32
  (sampled idx of the frame the box comes from), gt_iou float32 (IoU of the box
  with the window's ground-truth risk box; NaN when there is none).

Schema metadata: SCHEMA_VERSION and the model fingerprint.

PREDICTIONS_TABLE — one row per scored-for-response window (every window of the
clip by default), the model's baseline outputs for the Test1 metrics:
  session, clip_id, window_end_idx int32, window_end_frame int64, timestamp_ms int64,
  split string, test2 bool, response int8 (label, -1 unlabelled), intention int8,
  p_go float32, p_stop float32, intention_prob list<float32>[12], model_fingerprint.
"""
from __future__ import annotations

import pyarrow as pa

SCHEMA_VERSION = "1"

RISK_SCORES_TABLE = "risk_scores"
PREDICTIONS_TABLE = "predictions"
SCORE_INFO = "score_info"  # JSON: model_fingerprint, code_version, windows_mode, labelled, variant, model_config

COL_SESSION = "session"
COL_CLIP_ID = "clip_id"
COL_WINDOW_END_FRAME = "window_end_frame"
COL_TIMESTAMP_MS = "timestamp_ms"
COL_TRACK_ID = "track_id"
COL_CLASS = "class"
BOX = ("x1", "y1", "x2", "y2")
COL_GO_BASELINE = "go_baseline"
COL_GO_REMOVED = "go_removed"
COL_RISK_SCORE = "risk_score"
COL_DELTA = "delta"
COL_RANK = "rank"
COL_METHOD = "method"
COL_MODEL_FINGERPRINT = "model_fingerprint"
COL_CODE_VERSION = "code_version"
# extras
COL_WINDOW_END_IDX = "window_end_idx"
COL_SPLIT = "split"
COL_TEST2 = "test2"
COL_PREDICTED_STOP = "predicted_stop"
COL_ATTENTION = "attention"
COL_FRAMES_PRESENT = "frames_present"
COL_LAST_FRAME_IDX = "last_frame_idx"
COL_GT_IOU = "gt_iou"

METHOD_CAUSATION = "causation"
METHOD_CORRELATION = "correlation"
METHOD_RANDOM = "random"
METHODS = (METHOD_CAUSATION, METHOD_CORRELATION, METHOD_RANDOM)

META_SCHEMA_VERSION = b"schema_version"
META_MODEL_FINGERPRINT = b"model_fingerprint"

RISK_SCORES_FIELDS = (
    pa.field(COL_SESSION, pa.string()),
    pa.field(COL_CLIP_ID, pa.string()),
    pa.field(COL_WINDOW_END_FRAME, pa.int64()),
    pa.field(COL_TIMESTAMP_MS, pa.int64()),
    pa.field(COL_TRACK_ID, pa.int64()),
    pa.field(COL_CLASS, pa.string()),
    *(pa.field(c, pa.float32()) for c in BOX),
    pa.field(COL_GO_BASELINE, pa.float32()),
    pa.field(COL_GO_REMOVED, pa.float32()),
    pa.field(COL_RISK_SCORE, pa.float32()),
    pa.field(COL_DELTA, pa.float32()),
    pa.field(COL_RANK, pa.int32()),
    pa.field(COL_METHOD, pa.string()),
    pa.field(COL_MODEL_FINGERPRINT, pa.string()),
    pa.field(COL_CODE_VERSION, pa.string()),
    pa.field(COL_WINDOW_END_IDX, pa.int32()),
    pa.field(COL_SPLIT, pa.string()),
    pa.field(COL_TEST2, pa.bool_()),
    pa.field(COL_PREDICTED_STOP, pa.bool_()),
    pa.field(COL_ATTENTION, pa.float32()),
    pa.field(COL_FRAMES_PRESENT, pa.int16()),
    pa.field(COL_LAST_FRAME_IDX, pa.int32()),
    pa.field(COL_GT_IOU, pa.float32()),
)
RISK_SCORES_COLUMNS = tuple(f.name for f in RISK_SCORES_FIELDS)

COL_RESPONSE = "response"
COL_INTENTION = "intention"
COL_P_GO = "p_go"
COL_P_STOP = "p_stop"
COL_INTENTION_PROB = "intention_prob"

PREDICTIONS_FIELDS = (
    pa.field(COL_SESSION, pa.string()),
    pa.field(COL_CLIP_ID, pa.string()),
    pa.field(COL_WINDOW_END_IDX, pa.int32()),
    pa.field(COL_WINDOW_END_FRAME, pa.int64()),
    pa.field(COL_TIMESTAMP_MS, pa.int64()),
    pa.field(COL_SPLIT, pa.string()),
    pa.field(COL_TEST2, pa.bool_()),
    pa.field(COL_RESPONSE, pa.int8()),
    pa.field(COL_INTENTION, pa.int8()),
    pa.field(COL_P_GO, pa.float32()),
    pa.field(COL_P_STOP, pa.float32()),
    pa.field(COL_INTENTION_PROB, pa.list_(pa.float32())),
    pa.field(COL_MODEL_FINGERPRINT, pa.string()),
)
PREDICTIONS_COLUMNS = tuple(f.name for f in PREDICTIONS_FIELDS)


def _metadata(model_fingerprint: str) -> dict[bytes, bytes]:
    return {META_SCHEMA_VERSION: SCHEMA_VERSION.encode(), META_MODEL_FINGERPRINT: model_fingerprint.encode()}


def risk_scores_schema(model_fingerprint: str = "") -> pa.Schema:
    """Arrow schema of RISK_SCORES_TABLE with its metadata."""
    return pa.schema(list(RISK_SCORES_FIELDS), metadata=_metadata(model_fingerprint))


def predictions_schema(model_fingerprint: str = "") -> pa.Schema:
    """Arrow schema of PREDICTIONS_TABLE with its metadata."""
    return pa.schema(list(PREDICTIONS_FIELDS), metadata=_metadata(model_fingerprint))
