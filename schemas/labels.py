"""`labels` artifact: per-sampled-frame labels and the windows table (HDDS).

FRAMES_TABLE, one row per sampled frame of the clip:
  sampled_idx int32, source_frame int64, timestamp_ms int64,
  intention int8 (index into hdd_layout.INTENTION_CLASSES),
  response int8 (0 go, 1 stop), response_raw string (go/stop/deviate),
  cause string (hdd_layout.CAUSE_CLASSES), risk_x1..risk_y2 float32 (source px, NaN if none),
  risk_track_id int64 (-1 unless the source knows it; SynthHDD instance id)

WINDOWS_TABLE, one row per window owned by this clip (T = 20 sampled frames
ending at window_end_idx; labels are those of frame end (+ label_offset)):
  session, clip_id, window_end_idx int32 (sampled idx within the clip),
  window_end_frame int64 (source frame), timestamp_ms int64,
  intention int8, response int8, cause string, split string (train/test1),
  test2 bool, risk_x1..risk_y2 float32 (source px), risk_track_id int64

COUNTERFACTUAL_TABLE (SynthHDD only; absent otherwise), one row per
(test2 window, ground-truth object visible at its last frame):
  window_end_frame int64, instance_id int64, class string,
  x1,y1,x2,y2 float32 (source px), causal bool (removing it makes the ego not stop)
"""
from __future__ import annotations

SCHEMA_VERSION = "1"
WINDOW_LENGTH = 20  # T: sampled frames per window (paper)

FRAMES_TABLE = "frames"
WINDOWS_TABLE = "windows"
COUNTERFACTUAL_TABLE = "counterfactual"

COL_SESSION = "session"
COL_CLIP_ID = "clip_id"
COL_SAMPLED_IDX = "sampled_idx"
COL_SOURCE_FRAME = "source_frame"
COL_TIMESTAMP_MS = "timestamp_ms"
COL_INTENTION = "intention"
COL_RESPONSE = "response"
COL_RESPONSE_RAW = "response_raw"
COL_CAUSE = "cause"
RISK_BOX = ("risk_x1", "risk_y1", "risk_x2", "risk_y2")
COL_RISK_TRACK_ID = "risk_track_id"

COL_WINDOW_END_IDX = "window_end_idx"
COL_WINDOW_END_FRAME = "window_end_frame"
COL_SPLIT = "split"
COL_TEST2 = "test2"

COL_INSTANCE_ID = "instance_id"
COL_CLASS = "class"
BOX = ("x1", "y1", "x2", "y2")
COL_CAUSAL = "causal"

RESPONSE_GO = 0
RESPONSE_STOP = 1
