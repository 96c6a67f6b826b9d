"""`labels` artifact: per-sampled-frame labels and the windows table (HDDS).

FRAMES_TABLE, one row per sampled frame of the clip:
  sampled_idx int32, source_frame int64, timestamp_ms int64,
  intention int8 (index into hdd_layout.INTENTION_CLASSES),
  response int8 (0 go, 1 stop), response_raw string (go/stop/deviate),
  cause string (hdd_layout.CAUSE_CLASSES), risk_x1..risk_y2 float32 (source px, NaN if none),
  risk_track_id int64 (-1 unless the source knows it; SynthHDD instance id),
  event_id int64 (the Stop/Deviate event covering the frame: its start in ms from the
      session's first frame, unique within a session; -1 outside any event),
  ego_speed_mps, ego_accel_mps2 float32 (CAN table at that frame; NaN without one)

WINDOWS_TABLE, one row per window owned by this clip (T = 20 sampled frames
ending at window_end_idx; labels are those of frame end (+ label_offset)):
  session, clip_id, window_end_idx int32 (sampled idx within the clip),
  window_end_frame int64 (source frame), timestamp_ms int64,
  intention int8, response int8, cause string, split string (train/val/test1),
  test2 bool, risk_x1..risk_y2 float32 (source px), risk_track_id int64,
  event_id int64, test2_mid bool, test2_dense bool, response_next int8 (response of the
  sampled frame after the label frame; -1 past the session's end or unlabelled),
  ego_speed_mps, ego_accel_mps2 float32 (at the label frame)

The three Test2 sets (stages/metrics/test2_sets.py; flags are only set on
val/test windows):
  test2       one frame per (Stop event, risk object), response Stop: on sources with
              dense risk boxes (SynthHDD) the first frame of the event at which that
              object carries the risk box; on HDD the frames carrying a risk-box
              annotation (paper Table 1: 630 frames = 630 risk objects);
  test2_mid   the same (event, risk object) pairs at the middle of the frames where the
              object carries the box;
  test2_dense every window whose label frame has a Test2 cause and a risk box (the
              set evaluated before the paper protocol landed).

COUNTERFACTUAL_TABLE (SynthHDD only; absent otherwise), one row per
(window in any Test2 set or whose label is Stop, ground-truth object visible at
its label frame):
  window_end_frame int64, instance_id int64, class string,
  x1,y1,x2,y2 float32 (source px), causal bool (removing it makes the ego not stop)
"""
from __future__ import annotations

from schemas import common as CM

SCHEMA_VERSION = "2"
WINDOW_LENGTH = 20  # T: sampled frames per window (paper)

FRAMES_TABLE = "frames"
WINDOWS_TABLE = "windows"
COUNTERFACTUAL_TABLE = "counterfactual"

COL_SESSION = CM.COL_SESSION
COL_CLIP_ID = CM.COL_CLIP_ID
COL_SAMPLED_IDX = "sampled_idx"
COL_SOURCE_FRAME = "source_frame"
COL_TIMESTAMP_MS = CM.COL_TIMESTAMP_MS
COL_INTENTION = "intention"
COL_RESPONSE = "response"
COL_RESPONSE_RAW = "response_raw"
COL_CAUSE = "cause"
RISK_BOX = ("risk_x1", "risk_y1", "risk_x2", "risk_y2")
COL_RISK_TRACK_ID = "risk_track_id"

COL_WINDOW_END_IDX = "window_end_idx"
COL_WINDOW_END_FRAME = "window_end_frame"
COL_SPLIT = CM.COL_SPLIT
COL_TEST2 = "test2"
COL_TEST2_MID = "test2_mid"
COL_TEST2_DENSE = "test2_dense"
COL_EVENT_ID = "event_id"
COL_RESPONSE_NEXT = "response_next"
COL_EGO_SPEED = "ego_speed_mps"
COL_EGO_ACCEL = "ego_accel_mps2"
NO_EVENT = -1

# window split values (clip splits are train / val / test)
SPLIT_TRAIN = "train"
SPLIT_VAL = "val"
SPLIT_TEST1 = "test1"

# the named Test2 sets: name -> windows-table flag column
TEST2_SETS = {"test2": COL_TEST2, "test2_mid": COL_TEST2_MID, "test2_dense": COL_TEST2_DENSE}

COL_INSTANCE_ID = CM.COL_INSTANCE_ID
COL_CLASS = CM.COL_CLASS
BOX = CM.BOX
COL_CAUSAL = "causal"

RESPONSE_GO = 0
RESPONSE_STOP = 1
