"""Events tables, EAF parsing (and its safety guard), pickles, label mapping."""
from __future__ import annotations

import pickle

import numpy as np
import pandas as pd
import pytest

from stages.sources import annotations as A
from stages.sources.errors import AnnotationError
from tests.sources.hddfix import EAF_B, SESSION_B


def test_map_event_ids_names_and_unknown():
    maps = A.event_maps()
    assert A.map_event("goal", 7, maps) == ("goal", "left turn")
    assert A.map_event(None, 88, maps) == ("stimulus", "deviate")  # layer inferred from the id
    assert A.map_event("cause", "22", maps) == ("cause", "crossing pedestrian")
    assert A.map_event("Stimulus-driven", "stop", maps) == ("stimulus", "stop")
    assert A.map_event("goal", 999, maps) is None
    custom = A.event_maps(goal={"3": "u-turn"})
    assert A.map_event("goal", 3, custom) == ("goal", "u-turn")
    with pytest.raises(AnnotationError, match="goal_events: unknown labels"):
        A.event_maps(goal={3: "uturn"})


def test_eaf_parsing(tmp_path):
    p = tmp_path / f"{SESSION_B}.eaf"
    p.write_text(EAF_B)
    ev = A.events_from_eaf(str(p), A.event_maps())
    got = sorted(map(tuple, ev.values.tolist()))
    assert got == sorted([("goal", "right turn", 6000.0, 9000.0), ("stimulus", "stop", 12000.0, 13000.0),
                          ("cause", "crossing pedestrian", 12000.0, 13000.0)])


def test_eaf_with_entities_is_refused(tmp_path):
    p = tmp_path / "evil.eaf"
    p.write_text('<?xml version="1.0"?><!DOCTYPE a [<!ENTITY x "xx">]><ANNOTATION_DOCUMENT>&x;</ANNOTATION_DOCUMENT>')
    with pytest.raises(AnnotationError, match=r"evil\.eaf.*DTD"):
        A.events_from_eaf(str(p), A.event_maps())


def test_broken_eaf(tmp_path):
    p = tmp_path / "broken.eaf"
    p.write_text("<ANNOTATION_DOCUMENT><TIER>")
    with pytest.raises(AnnotationError, match=r"broken\.eaf: not valid EAF XML"):
        A.events_from_eaf(str(p), A.event_maps())


def test_pickle_only_when_trusted(tmp_path):
    rows = [{"session_id": "1", "layer": "goal", "event_type": 7, "start_ms": 0, "end_ms": 100}]
    p = tmp_path / "index.pkl"
    p.write_bytes(pickle.dumps(rows))
    with pytest.raises(AnnotationError, match="trust_pickle"):
        A.events_from_table(str(p), "1", A.event_maps())
    ev = A.events_from_table(str(p), "1", A.event_maps(), trust_pickle=True)
    assert ev["label"].tolist() == ["left turn"]


def test_events_table_missing_columns(tmp_path):
    p = tmp_path / "events.csv"
    pd.DataFrame({"session_id": ["1"], "start_ms": [0]}).to_csv(p, index=False)
    with pytest.raises(AnnotationError, match=r"events\.csv: events table lacks columns"):
        A.events_from_table(str(p), "1", A.event_maps())


def test_frame_labels_inclusive_hdd_frames_and_later_event_wins():
    ev = pd.DataFrame([("goal", "left turn", 1000, 3000), ("goal", "merge", 2000, 2500),
                       ("stimulus", "deviate", 1000, 1000), ("cause", "congestion", 0, 500)],
                      columns=list(A.EVENTS_FRAME_COLUMNS))
    ts = np.arange(0, 4000, 1000 / 3.0)  # 3 fps
    intention, resp, cause = A.frame_labels(ev, ts, 30.0)
    lt, mg = 2, 10
    assert intention.tolist() == [0, 0, 0, lt, lt, lt, mg, mg, lt, lt, 0, 0]
    assert resp.tolist()[3] == "deviate" and resp.tolist().count("deviate") == 1
    assert cause.tolist()[:3] == ["congestion", "congestion", "none"]


def test_nearest_boxes_tolerance():
    boxes = pd.DataFrame({"frame": [100, 130], "x1": [1.0, 2.0], "y1": [1.0, 2.0], "x2": [5.0, 6.0],
                          "y2": [5.0, 6.0], "cause": ["", ""], "track_id": [3, 4]})
    box, tid = A.nearest_boxes(boxes, np.array([90, 100, 110, 120, 126, 140]), 5)
    assert tid.tolist() == [-1, 3, -1, -1, 4, -1]
    assert np.isnan(box[0]).all() and box[1].tolist() == [1, 1, 5, 5]
