"""The `videos` source's optional labels table (CSV or Parquet, given by the user).

One row per labelled frame (stages/sources/labels_table.py reads it):
  video (file name) or session (id), frame (source frame) or timestamp_ms,
  and any of intention (hdd_layout.INTENTION_CLASSES index or name), response
  (0/1 or go/stop/deviate), cause (hdd_layout.CAUSE_CLASSES), split (train/val/test;
  anything else is test).
"""
from __future__ import annotations

from schemas import common as CM

COL_VIDEO = "video"
COL_SESSION = CM.COL_SESSION
COL_FRAME = CM.COL_FRAME
COL_TIMESTAMP_MS = CM.COL_TIMESTAMP_MS
COL_INTENTION = "intention"
COL_RESPONSE = "response"
COL_CAUSE = "cause"
COL_SPLIT = CM.COL_SPLIT
COLUMNS = (COL_VIDEO, COL_SESSION, COL_FRAME, COL_TIMESTAMP_MS, COL_INTENTION, COL_RESPONSE, COL_CAUSE,
           COL_SPLIT)
