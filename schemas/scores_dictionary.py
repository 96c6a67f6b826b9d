"""The data dictionary of the risk-scores table (schemas/scores.py), one line per column.

`pipeline export risk-scores` (stages/report/export.py) writes each line into the Parquet
field metadata (FIELD_DESCRIPTION) and the export's _README.md.  It lives apart from
schemas/scores.py because the stages that write the table import that module, so any edit
there re-runs them; rewording a description must not.  A test keeps the keys equal to
RISK_SCORES_COLUMNS.
"""
from __future__ import annotations

from schemas import scores as SC

FIELD_DESCRIPTION = b"description"

RISK_SCORES_DESCRIPTIONS = {
    SC.COL_SESSION: "driving session the clip belongs to (the export's hive partition key)",
    SC.COL_CLIP_ID: "clip id, unique across the catalog's sources",
    SC.COL_WINDOW_END_FRAME: "source-video frame of the window's last (label) frame",
    SC.COL_TIMESTAMP_MS: "time of that frame from the start of the clip, in milliseconds",
    SC.COL_TRACK_ID: "object id (a stitched object; its tracklets are its fragments)",
    SC.COL_CLASS: "object class (car, truck, bus, pedestrian, ...)",
    "x1": "box left at the object's last frame in the window, source-video pixels",
    "y1": "box top at the object's last frame in the window, source-video pixels",
    "x2": "box right at the object's last frame in the window, source-video pixels",
    "y2": "box bottom at the object's last frame in the window, source-video pixels",
    SC.COL_GO_BASELINE: "P(go) of the driver model with no intervention (the same on every row of a window)",
    SC.COL_GO_REMOVED: "P(go) with this object removed from every frame of the window",
    SC.COL_RISK_SCORE: "the method's risk score, higher = more risky (see `method`)",
    SC.COL_DELTA: "go_removed - go_baseline: how far removing the object moves the model towards Go",
    SC.COL_RANK: "1 = the method's pick within (window, method): candidates first by descending score",
    SC.COL_METHOD: ("causation (= go_removed), causation_placebo, correlation, correlation_mean, random, "
                    "nearest, largest_box, hole_volume, and the attention baselines where they were scored"),
    SC.COL_MODEL_FINGERPRINT: "fingerprint of the trained driver model that scored the row",
    SC.COL_CODE_VERSION: "package version (+ git describe) of the code that scored the row",
    SC.COL_WINDOW_END_IDX: "index of the window's last frame among the clip's sampled frames",
    SC.COL_SPLIT: "train, val or test1: the split of the session (empty when unlabelled)",
    SC.COL_TEST2: "the window is in the Test2 set (a Stop caused by an object, paper §7.1)",
    SC.COL_PREDICTED_STOP: "the model predicts Stop with no intervention (go_baseline < 0.5)",
    SC.COL_ATTENTION: "the correlation score (Ego-Thing attention at the last graph step), on every row",
    SC.COL_FRAMES_PRESENT: "frames of the window in which the object is a graph node",
    SC.COL_LAST_FRAME_IDX: "sampled frame index the box comes from",
    SC.COL_GT_IOU: "IoU of the box with the window's ground-truth risk box (NaN when there is none)",
    SC.COL_CANDIDATE: "the object is matched to a detection at the window's last frame (only these are picks)",
    SC.COL_GO_PLACEBO: "P(go) with a same-size hole where there is no object (NaN where none was placed)",
    SC.COL_PLACEBO_CLEAR: "the placebo hole overlapped no detected object",
    SC.COL_ATTENTION_LAST: "Ego-Thing attention at the last frame",
    SC.COL_DISTANCE: "3D distance from the ego at the box's frame (m if depth is metric; NaN if unknown)",
    SC.COL_HOLE_AREA: "area of the removed boxes, model pixels, summed over the frames of the window",
    SC.COL_FRAGMENTS: "tracklets of the object that have a box in the window",
}
