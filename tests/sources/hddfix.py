"""Test helper: build a tiny HDD-layout release (videos, events, EAF, risk boxes, splits).

Sessions (30 fps, 320x180, numbered frames):
  A 201706061647  train  20 s (600 frames), labels from the events table (CSV)
  B 201706071020  test   20 s, labels from an EAF file (ids), risk boxes
The events are chosen so tests can check: a goal event crossing a clip
boundary, a Deviate (mapped to Stop), a stop with a Test2 cause + risk box.
"""
from __future__ import annotations

import os

import pandas as pd

from tests.sources.videogen import write_video

SESSION_A = "201706061647"
SESSION_B = "201706071020"
FOLDER_A = "20170606/2017-06-06-16-47-00_new_0.75"
FOLDER_B = "20170607/2017-06-07-10-20-30_new_0.75"

# events of A (ms). ids: goal 7 = left turn, 1 = intersection passing; stimulus 85 stop, 88 deviate;
# cause 16 congestion.
EVENTS_A = [
    ("goal", 7, 2000, 5000),        # left turn, frames 60..150
    ("goal", 1, 9000, 14000),       # intersection passing, frames 270..420 (crosses clips)
    ("stimulus", 88, 7000, 8000),   # deviate -> Stop, frames 210..240 (sampled 21..24)
    ("stimulus", 85, 15000, 16000),  # stop, frames 450..480
    ("cause", 16, 15000, 16000),    # congestion
]
EAF_B = """<?xml version="1.0" encoding="UTF-8"?>
<ANNOTATION_DOCUMENT AUTHOR="" DATE="2017-06-07" FORMAT="3.0" VERSION="3.0">
 <HEADER MEDIA_FILE="" TIME_UNITS="milliseconds"/>
 <TIME_ORDER>
  <TIME_SLOT TIME_SLOT_ID="ts1" TIME_VALUE="6000"/>
  <TIME_SLOT TIME_SLOT_ID="ts2" TIME_VALUE="9000"/>
  <TIME_SLOT TIME_SLOT_ID="ts3" TIME_VALUE="12000"/>
  <TIME_SLOT TIME_SLOT_ID="ts4" TIME_VALUE="13000"/>
 </TIME_ORDER>
 <TIER LINGUISTIC_TYPE_REF="default" TIER_ID="Goal-oriented">
  <ANNOTATION><ALIGNABLE_ANNOTATION ANNOTATION_ID="a1" TIME_SLOT_REF1="ts1" TIME_SLOT_REF2="ts2">
   <ANNOTATION_VALUE>0</ANNOTATION_VALUE></ALIGNABLE_ANNOTATION></ANNOTATION>
 </TIER>
 <TIER LINGUISTIC_TYPE_REF="default" TIER_ID="Stimulus-driven">
  <ANNOTATION><ALIGNABLE_ANNOTATION ANNOTATION_ID="a2" TIME_SLOT_REF1="ts3" TIME_SLOT_REF2="ts4">
   <ANNOTATION_VALUE>86</ANNOTATION_VALUE></ALIGNABLE_ANNOTATION></ANNOTATION>
 </TIER>
 <TIER LINGUISTIC_TYPE_REF="default" TIER_ID="Cause">
  <ANNOTATION><ALIGNABLE_ANNOTATION ANNOTATION_ID="a3" TIME_SLOT_REF1="ts3" TIME_SLOT_REF2="ts4">
   <ANNOTATION_VALUE>22</ANNOTATION_VALUE></ALIGNABLE_ANNOTATION></ANNOTATION>
 </TIER>
</ANNOTATION_DOCUMENT>
"""
# risk boxes of B: source frames 360..390 every 10 frames (crossing pedestrian, stop 12-13 s)
RISK_B = [(SESSION_B, f, 10.0, 20.0, 50.0, 90.0, "crossing pedestrian", 7) for f in range(360, 391, 10)]


def build_release(root, n_frames: int = 600, with_eaf: bool = True) -> str:
    root = str(root)
    for folder in (FOLDER_A, FOLDER_B):
        d = os.path.join(root, folder, "camera", "center")
        os.makedirs(d, exist_ok=True)
        write_video(os.path.join(d, "video.mp4"), n_frames, fps=30)
    os.makedirs(os.path.join(root, "annotations", "eaf"), exist_ok=True)
    pd.DataFrame([(SESSION_A, layer, t, s, e) for layer, t, s, e in EVENTS_A],
                 columns=["session_id", "layer", "event_type", "start_ms", "end_ms"]).to_csv(
        os.path.join(root, "annotations", "events.csv"), index=False)
    if with_eaf:
        with open(os.path.join(root, "annotations", "eaf", f"{SESSION_B}.eaf"), "w") as fh:
            fh.write(EAF_B)
    pd.DataFrame(RISK_B, columns=["session_id", "frame", "x1", "y1", "x2", "y2", "cause", "track_id"]).to_parquet(
        os.path.join(root, "annotations", "risk_boxes.parquet"))
    os.makedirs(os.path.join(root, "splits"), exist_ok=True)
    with open(os.path.join(root, "splits", "train.txt"), "w") as fh:
        fh.write(SESSION_A + "\n")
    with open(os.path.join(root, "splits", "test.txt"), "w") as fh:
        fh.write(SESSION_B + "\n")
    return root
