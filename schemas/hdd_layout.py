"""On-disk layout of an HDD-style release, shared by the HDD reader and SynthHDD.

Nobody here can see the licensed release, so every pattern below is a default
that the catalog can override.  SynthHDD writes exactly this layout so that it
goes through the same reader as the real data.

::

    <root>/
      <YYYYMMDD>/<YYYY-MM-DD-hh-mm-ss>_new_0.75/camera/center/<name>.mp4
      <YYYYMMDD>/<YYYY-MM-DD-hh-mm-ss>_new_0.75/camera/center/timestamps.csv   optional: frame,timestamp_ms
      <YYYYMMDD>/<YYYY-MM-DD-hh-mm-ss>_new_0.75/general/can.parquet           optional CAN-like sensors
      <YYYYMMDD>/<YYYY-MM-DD-hh-mm-ss>_new_0.75/calibration.json              optional (SynthHDD): camera
      annotations/events.parquet   (or .csv)  columns EVENT_COLUMNS
      annotations/eaf/<session_id>.eaf        optional ELAN files (alternative to the events table)
      annotations/risk_boxes.parquet          columns RISK_BOX_COLUMNS (Test2 boxes)
      splits/train.txt, splits/test.txt       one session id per line
      splits/val.txt                          optional validation sessions (SynthHDD always writes it)
      ground_truth/<session_id>/...           SynthHDD only (see schemas/synth.py)

A session id is ``YYYYMMDDhhmm`` (12 digits) taken from the session folder name.
Frames are 30 fps source frames; an event's frames are ``int(ms * 0.03)``.
"""
from __future__ import annotations

from schemas import common as CM

SESSION_GLOB = "*/*_new_0.75"
VIDEO_GLOB = "camera/center/*.mp4"
TIMESTAMPS_FILE = "camera/center/timestamps.csv"
CAN_FILE = "general/can.parquet"
CALIBRATION_FILE = "calibration.json"
# its keys (json): K (3x3 at source size), width, height, camera_height_m, pitch_rad
CALIBRATION_K = "K"
CALIBRATION_WIDTH = "width"
CALIBRATION_HEIGHT = "height"
EVENTS_FILE = "annotations/events.parquet"
EAF_DIR = "annotations/eaf"
RISK_BOXES_FILE = "annotations/risk_boxes.parquet"
# clip split -> session list; "val" is optional on real HDD (no file = no validation split)
SPLIT_FILES = {"train": "splits/train.txt", "val": "splits/val.txt", "test": "splits/test.txt"}
OPTIONAL_SPLITS = ("val",)
GROUND_TRUTH_DIR = "ground_truth"

SOURCE_FPS = 30.0  # HDD: 30 fps video, labels at 3 fps

# timestamps CSV (TIMESTAMPS_FILE)
TIMESTAMPS_COLUMNS = (CM.COL_FRAME, CM.COL_TIMESTAMP_MS)

# events table
COL_SESSION_ID = "session_id"  # the session folder name or its id
COL_LAYER = "layer"            # LAYER_* below
COL_EVENT_TYPE = "event_type"  # a raw event id of the layer (DEFAULT_*_EVENTS) or its name
COL_START_MS = "start_ms"
COL_END_MS = "end_ms"
EVENT_COLUMNS = (COL_SESSION_ID, COL_LAYER, COL_EVENT_TYPE, COL_START_MS, COL_END_MS)
# layer names as used in the events table
LAYER_GOAL = "goal"
LAYER_STIMULUS = "stimulus"
LAYER_CAUSE = "cause"

# risk-object boxes for Test2 (source pixels, 30 fps source frame)
COL_CAUSE = "cause"  # CAUSE_CLASSES name
RISK_BOX_COLUMNS = (COL_SESSION_ID, CM.COL_FRAME, *CM.BOX, COL_CAUSE, CM.COL_TRACK_ID)

# The 12 goal-oriented classes of HDD (0 = background), in the index order the
# model uses.
INTENTION_CLASSES = (
    "background",
    "intersection passing",
    "left turn",
    "right turn",
    "left lane change",
    "right lane change",
    "left lane branch",
    "right lane branch",
    "crosswalk passing",
    "railroad passing",
    "merge",
    "u-turn",
)

RESPONSE_GO = "go"
RESPONSE_STOP = "stop"
RESPONSE_CLASSES = (RESPONSE_GO, RESPONSE_STOP)  # Deviate is mapped to Stop (paper, HDDS)

CAUSE_CLASSES = (
    "none",
    "congestion",
    "sign",
    "red light",
    "crossing vehicle",
    "parked vehicle",
    "crossing pedestrian",
)
TEST2_CAUSES = ("congestion", "crossing pedestrian", "crossing vehicle", "parked vehicle")

# Default event-id tables (the catalog may override them).  Raw HDD event ids:
# goal layer 0-15, cause layer 16-31, stimulus-driven layer 85-94 (public loaders).
DEFAULT_GOAL_EVENTS = {
    0: "right turn", 1: "intersection passing", 2: "merge", 3: "left lane change",
    4: "right lane branch", 5: "right lane change", 6: "intersection passing",
    7: "left turn", 8: "crosswalk passing", 9: "background", 10: "railroad passing",
    11: "left lane branch", 12: "u-turn", 13: "background", 14: "background", 15: "background",
}
DEFAULT_CAUSE_EVENTS = {
    16: "congestion", 17: "sign", 18: "red light", 19: "crossing vehicle",
    20: "parked vehicle", 22: "crossing pedestrian",
}
# stimulus-driven: "stop" or "deviate" (both become the Stop response)
DEFAULT_STIMULUS_EVENTS = {
    85: "stop", 86: "stop", 87: "stop", 88: "deviate", 89: "stop",
    90: "stop", 91: "deviate", 92: "deviate", 93: "deviate",
}
