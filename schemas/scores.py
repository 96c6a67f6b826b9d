"""`score` artifact: the analysts' `risk_scores` table and the per-window predictions.

RISK_SCORES_TABLE — one row per (window, tracklet present in the window, method).
Candidates (``candidate``) are the tracklets matched to a detection at the window's
last (label) frame; only they can be a method's pick (rank 1).
docs/DATA_MODEL.md columns first, then documented extras:

  session string, clip_id string, window_end_frame int64 (source frame),
  timestamp_ms int64, track_id int64, class string (labelspace.THING_CLASSES),
  x1, y1, x2, y2 float32 — the tracklet's box in SOURCE-video pixels at the last
      frame of the window in which the tracklet appears,
  go_baseline float32 — P(go) with no intervention (same for every row of a window),
  go_removed float32 — P(go) with this tracklet removed (a model output; the same
      for every method),
  risk_score float32 — the method's score, higher = more risky:
      causation: = go_removed (paper §6.4);
      causation_placebo: delta − (go_placebo − go_baseline) = go_removed − go_placebo,
          the effect of removing the object beyond removing a same-size hole where
          there is no object (stages/scoring/placebo.py); delta where no placebo
          could be placed;
      correlation: the Ego-Thing attention the object sends to ego at the last
          graph step (paper §6.4, "at the last frame");
      correlation_mean: the same attention, mean over the frames of the window
          where it is a valid node;
      random: a uniform draw in [0, 1) seeded by sha256(clip_id, window_end_frame);
      nearest: minus the 3D distance to ego at the box's frame (inf -> lowest);
      largest_box: the box's area (source px^2);
      hole_volume: box area (model px^2) summed over the frames it is removed in;
      pixel_attention (variant pixel_attention only): the last step's spatial attention
          mass inside the box at the last frame (stages/driver_model/attention.py);
      object_attention (variant object_attention only): the object's attention weight
          at the last frame;
      driver_attention (score param saliency_dir only): the mean of the user's
          driver-attention map inside the box at the box's frame (stages/scoring/saliency.py),
      single_shot (models with ModelConfig.single_shot only, beyond the paper): the
          single-shot risk head's prediction of delta for the object's node at the last
          frame, one forward pass (stages/driver_model/single_shot.py); 0 for a tracklet
          that is not a node there,
  delta float32 — go_removed − go_baseline,
  rank int32 — 1 = most risky within (window, method): candidates first by
      descending score, then the other tracklets; ties broken by track id,
  method string — one of METHODS,
  model_fingerprint string — the `train` artifact's fingerprint,
  code_version string — package version (+ git describe when available).
Extras:
  window_end_idx int32 (sampled idx in the clip), split string (train/test1 or
  "" when unlabelled), test2 bool, predicted_stop bool (go_baseline < 0.5),
  attention float32 (the correlation score, on every row), frames_present int16
  (frames of the window in which the tracklet is a node), last_frame_idx int32
  (sampled idx of the frame the box comes from), gt_iou float32 (IoU of the box
  with the window's ground-truth risk box; NaN when there is none),
  candidate bool, go_placebo float32 (P(go) with the placebo removed; NaN for
  non-candidates and where none could be placed), placebo_clear bool (the
  placebo overlapped no detected object), attention_last float32, distance
  float32 (m if depth is metric; NaN if unknown), hole_area float32, fragments
  int16 (the object's tracklets, after offline stitching, that have a box in the
  window; 1 when each tracklet is its own object).

Schema metadata: SCHEMA_VERSION and the model fingerprint.

PREDICTIONS_TABLE — one row per scored-for-response window (every window of the
clip by default), the model's baseline outputs for the Test1 metrics:
  session, clip_id, window_end_idx int32, window_end_frame int64, timestamp_ms int64,
  split string, test2 bool, response int8 (label, -1 unlabelled), intention int8,
  p_go float32, p_stop float32, intention_prob list<float32>[12], model_fingerprint.
"""
from __future__ import annotations

import pyarrow as pa

from schemas import common as CM

SCHEMA_VERSION = "3"  # 3: fragments

RISK_SCORES_TABLE = "risk_scores"
PREDICTIONS_TABLE = "predictions"
SCORE_INFO = "score_info"  # JSON object with the INFO_* keys
INFO_MODEL_FINGERPRINT = "model_fingerprint"
INFO_CODE_VERSION = "code_version"
INFO_WINDOWS_MODE = "windows_mode"    # the score param `windows`
INFO_FRAME_STRIDE = "frame_stride"
INFO_LABELLED = "labelled"
INFO_VARIANT = "variant"              # ModelConfig.variant
INFO_INTERVENTION_PATH = "intervention_path"
INFO_ROWS_PER_FORWARD = "intervention_rows_per_forward"
INFO_MODEL_CONFIG = "model_config"    # ModelConfig.to_dict()

COL_SESSION = CM.COL_SESSION
COL_CLIP_ID = CM.COL_CLIP_ID
COL_WINDOW_END_FRAME = "window_end_frame"
COL_TIMESTAMP_MS = CM.COL_TIMESTAMP_MS
COL_TRACK_ID = CM.COL_TRACK_ID
COL_CLASS = CM.COL_CLASS
BOX = CM.BOX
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
COL_SPLIT = CM.COL_SPLIT
COL_TEST2 = "test2"
COL_PREDICTED_STOP = "predicted_stop"
COL_ATTENTION = "attention"
COL_FRAMES_PRESENT = "frames_present"
COL_LAST_FRAME_IDX = "last_frame_idx"
COL_GT_IOU = "gt_iou"
COL_CANDIDATE = "candidate"
COL_GO_PLACEBO = "go_placebo"
COL_PLACEBO_CLEAR = "placebo_clear"
COL_ATTENTION_LAST = "attention_last"
COL_DISTANCE = "distance"
COL_HOLE_AREA = "hole_area"
COL_FRAGMENTS = "fragments"

METHOD_CAUSATION = "causation"
METHOD_CAUSATION_PLACEBO = "causation_placebo"
METHOD_CORRELATION = "correlation"
METHOD_CORRELATION_MEAN = "correlation_mean"
METHOD_RANDOM = "random"
METHOD_NEAREST = "nearest"
METHOD_LARGEST_BOX = "largest_box"
METHOD_HOLE_VOLUME = "hole_volume"
METHOD_PIXEL_ATTENTION = "pixel_attention"
METHOD_OBJECT_ATTENTION = "object_attention"
METHOD_DRIVER_ATTENTION = "driver_attention"
METHOD_SINGLE_SHOT = "single_shot"   # the single-shot risk head's predicted Δ P(go) (beyond the paper)
# every scored window has these
METHODS = (METHOD_CAUSATION, METHOD_CAUSATION_PLACEBO, METHOD_CORRELATION, METHOD_CORRELATION_MEAN,
           METHOD_RANDOM, METHOD_NEAREST, METHOD_LARGEST_BOX, METHOD_HOLE_VOLUME)
# only where they exist: a variant's attention read-out, the user's driver-attention maps
OPTIONAL_METHODS = (METHOD_PIXEL_ATTENTION, METHOD_OBJECT_ATTENTION, METHOD_DRIVER_ATTENTION, METHOD_SINGLE_SHOT)
ALL_METHODS = METHODS + OPTIONAL_METHODS
# methods that read the driver model's outputs (the rest need only perception)
MODEL_METHODS = (METHOD_CAUSATION, METHOD_CAUSATION_PLACEBO, METHOD_CORRELATION, METHOD_CORRELATION_MEAN)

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
    pa.field(COL_CANDIDATE, pa.bool_()),
    pa.field(COL_GO_PLACEBO, pa.float32()),
    pa.field(COL_PLACEBO_CLEAR, pa.bool_()),
    pa.field(COL_ATTENTION_LAST, pa.float32()),
    pa.field(COL_DISTANCE, pa.float32()),
    pa.field(COL_HOLE_AREA, pa.float32()),
    pa.field(COL_FRAGMENTS, pa.int16()),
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
