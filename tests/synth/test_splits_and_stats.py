"""SynthHDD's train / val / test session split and the Table-1 counts of the frames the pipeline evaluates.

The hand-written test replaces a small real release's annotation tables by tables written
here, so every expected count below is derived by hand from them (see the comments).
"""
from __future__ import annotations

import filecmp
import glob
import json
import os
import re

import numpy as np
import pandas as pd
import pytest

import stages.synth as SYN
from schemas import hdd_layout as HL
from schemas import labels as LB
from schemas import synth as SY
from stages.synth import SynthParams, generate
from stages.synth.stats import format_table, label_frames, table1

# ids of session_infos: 2017-06-01 09:00 + 2 min per session
S0, S1, S2 = "201706010900", "201706010902", "201706010904"
# 3 sessions, 10 s at 10 fps: test = index 1 (round(3 * 0.34) = 1, spread pick int(0.5 * 3 / 1) = 1);
# val among the other two [S0, S2]: round(3 * 0.34) = 1, pick int(0.5 * 2 / 1) = 1 -> S2; train S0.
SMALL = dict(sessions=3, seed=1, size=(64, 36), fps=10.0, duration=10.0, test_fraction=0.34,
             val_fraction=0.34, counterfactual=False, workers=1)


def _split_lists(root):
    out = {}
    for name, rel in HL.SPLIT_FILES.items():
        with open(os.path.join(root, rel)) as fh:
            out[name] = [x.strip() for x in fh if x.strip()]
    return out


# ---------------------------------------------------------------- choosing the sessions

def test_val_sessions_are_spread_over_the_non_test_sessions():
    ids = [f"s{k:02d}" for k in range(24)]
    p = SynthParams(sessions=24, test_fraction=0.25, val_fraction=0.1)
    # test: 6 picks int((q + 0.5) * 24 / 6) = 2, 6, 10, 14, 18, 22
    assert SYN.test_sessions(p, ids) == [ids[i] for i in (2, 6, 10, 14, 18, 22)]
    # val: round(24 * 0.1) = 2 of the 18 others, picks int(4.5) = 4 and int(13.5) = 13 of
    # [0 1 3 4 5 7 8 9 11 12 13 15 16 17 19 20 21 23] -> sessions 5 and 17
    assert SYN.val_sessions(p, ids) == [ids[5], ids[17]]
    # at least one val and one train session remain, however small val_fraction is
    assert SYN.val_sessions(SynthParams(sessions=3, test_fraction=0.34, val_fraction=0.01), ids[:3]) == [ids[2]]
    # val_fraction 0, or a single non-test session: no val session
    assert SYN.val_sessions(SynthParams(sessions=24, test_fraction=0.25, val_fraction=0.0), ids) == []
    assert SYN.val_sessions(SynthParams(sessions=2, test_fraction=0.3, val_fraction=0.3), ids[:2]) == []
    # a large val_fraction still leaves a train session: 4 ids, 1 test, 3 others -> 2 val
    assert len(SYN.val_sessions(SynthParams(sessions=4, test_fraction=0.25, val_fraction=0.7), ids[:4])) == 2


@pytest.mark.parametrize("kw", [dict(val_fraction=-0.1), dict(test_fraction=0.5, val_fraction=0.5),
                                dict(val_fraction=float("nan"))])
def test_bad_val_fraction_is_refused(kw):
    with pytest.raises(ValueError, match="val_fraction"):
        SynthParams(**kw)


def test_tiny_release_writes_the_val_split(tiny_release):
    lists = _split_lists(tiny_release)
    # TINY: 3 sessions, test_fraction 0.34 -> S1; default val_fraction 0.1 -> at least one of [S0, S2]:
    # pick int(0.5 * 2 / 1) = 1 -> S2
    assert lists == {"train": [S0], "val": [S2], "test": [S1]}
    with open(os.path.join(tiny_release, SY.SUMMARY_FILE)) as fh:
        summary = json.load(fh)
    assert (summary["train"], summary["val"], summary["test"]) == (1, 1, 1)


def test_split_does_not_change_what_a_session_contains(tmp_path):
    with_val = str(tmp_path / "val")
    no_val = str(tmp_path / "noval")
    generate(with_val, SynthParams(**SMALL))
    generate(no_val, SynthParams(**{**SMALL, "val_fraction": 0.0}))
    a, b = _split_lists(with_val), _split_lists(no_val)
    assert a == {"train": [S0], "val": [S2], "test": [S1]}
    assert b == {"train": [S0, S2], "val": [], "test": [S1]}
    assert os.path.getsize(os.path.join(no_val, HL.SPLIT_FILES["val"])) == 0  # written, empty
    for lists in (a, b):  # disjoint and covering every session
        ids = sum(lists.values(), [])
        assert sorted(ids) == [S0, S1, S2]
    rels = [HL.EVENTS_FILE, HL.RISK_BOXES_FILE]
    for sid, folder in ((S0, "20170601/2017-06-01-09-00-00_new_0.75"),
                        (S2, "20170601/2017-06-01-09-04-00_new_0.75")):
        gt = os.path.join(HL.GROUND_TRUTH_DIR, sid)
        rels += [os.path.join(folder, HL.CAN_FILE), os.path.join(folder, HL.TIMESTAMPS_FILE),
                 os.path.join(gt, SY.EGO_TABLE), os.path.join(gt, SY.AGENTS_TABLE)]
    for rel in rels:
        assert filecmp.cmp(os.path.join(with_val, rel), os.path.join(no_val, rel), shallow=False), rel


# ---------------------------------------------------------------- Table 1 on hand-written labels

# At 10 fps the timestamps are frame * 100 ms; 3 fps sampling takes source frame round(k * 10 / 3)
# for sampled index k = 0..29 (9900 ms / 333.3 ms -> 30 samples): k 19..29 end a window (11 per
# session) and sit on frames 63 67 70 73 77 80 83 87 90 93 97.  A sampled frame at t ms is on
# annotation frame round(t * 0.03) = 3 * frame; an event covers int(start * 0.03) .. int(end * 0.03).
EVENTS = [
    # S1 (test): left turn over k 18..24 (frames 60..80 -> annotation 180..240)
    (S1, "goal", 7, 6000, 8000),
    (S1, "stimulus", 85, 7000, 8000), (S1, "cause", 22, 7000, 8000),   # stop, k 21..24, crossing pedestrian
    (S1, "stimulus", 88, 8700, 9700), (S1, "cause", 16, 8700, 9700),   # deviate = Stop, k 26..29, congestion
    # S2 (val): stop k 21..24, crossing vehicle
    (S2, "stimulus", 86, 7000, 8000), (S2, "cause", 19, 7000, 8000),
    # S0 (train): stop k 27..29 (annotation 270..291), parked vehicle
    (S0, "stimulus", 85, 9000, 9700), (S0, "cause", 20, 9000, 9700),
]
# risk boxes on sampled frames (tolerance at 10 fps: round(10 / 3 / 2) = 2 source frames)
RISK = [
    (S1, 73, "crossing pedestrian", 7), (S1, 77, "crossing pedestrian", 7),   # k 22, 23
    (S1, 80, "crossing pedestrian", 9),                                       # k 24: a second object
    (S1, 83, "crossing pedestrian", 5),                                       # k 25: Go frame, cause none
    (S1, 90, "congestion", 3), (S1, 93, "congestion", 3), (S1, 97, "congestion", 3),  # k 27, 28, 29
    (S2, 77, "crossing vehicle", 4),                                          # k 23 (val session)
    (S0, 93, "parked vehicle", 8),                                            # k 28 (train session)
]


@pytest.fixture(scope="module")
def hand_release(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("hand") / "release")
    generate(root, SynthParams(**SMALL))
    ev = pd.DataFrame(EVENTS, columns=list(HL.EVENT_COLUMNS)).astype(
        {"event_type": np.int64, "start_ms": np.int64, "end_ms": np.int64})
    ev.to_parquet(os.path.join(root, HL.EVENTS_FILE), index=False)
    rb = pd.DataFrame([(s, f, 10.0, 12.0, 20.0, 30.0, c, t) for s, f, c, t in RISK], columns=list(HL.RISK_BOX_COLUMNS))
    rb.astype({"x1": np.float32, "y1": np.float32, "x2": np.float32, "y2": np.float32}).to_parquet(
        os.path.join(root, HL.RISK_BOXES_FILE), index=False)
    return root


def test_table1_counts_hand_written_labels(hand_release):
    tabs = table1(hand_release)
    ir = tabs["intention_response"]
    # train S0: 11 windows, stop k 27..29; val S2: stop k 21..24; test S1: left turn k 19..24
    # (go 19, 20; stop 21..24), background k 25..29 (go 25; stop 26..29)
    expected = pd.DataFrame({"go": [8, 7, 2, 1], "stop": [3, 4, 4, 4]},
                            index=pd.MultiIndex.from_tuples([("train", "background"), ("val", "background"),
                                                             ("test1", "left turn"), ("test1", "background")]))
    got = ir.loc[list(expected.index)]
    assert got.to_numpy().tolist() == expected.to_numpy().tolist()
    assert int(ir.to_numpy().sum()) == 33 and list(ir.index.get_level_values(0).unique()) == ["train", "val", "test1"]
    # test2, test sessions only: (7000 ms, object 7) -> k 22, (7000, 9) -> k 24, (8700, 3) -> k 27.
    # The val session's crossing vehicle and the train session's parked vehicle are not counted.
    assert tabs["test2"].to_dict() == {"congestion": 1, "crossing pedestrian": 2, "crossing vehicle": 0,
                                       "parked vehicle": 0}
    sets = tabs["test2_sets"]
    assert sets["test2"].equals(tabs["test2"])
    # mid: object 7 over k 22, 23 -> the later middle 23; object 9 -> 24; object 3 over 27..29 -> 28
    assert sets["test2_mid"].to_dict() == tabs["test2"].to_dict()
    # dense: every window with a Test2 cause and a box: k 22, 23, 24 (pedestrian), 27, 28, 29 (congestion)
    assert sets["test2_dense"].to_dict() == {"congestion": 3, "crossing pedestrian": 3, "crossing vehicle": 0,
                                             "parked vehicle": 0}
    text = format_table(tabs)
    assert "total test2: 3" in text and "test2 sets: test2 3, test2_mid 3, test2_dense 6" in text


def test_label_frames_carry_events_objects_and_sets(hand_release):
    lf = label_frames(hand_release)
    assert {c: str(lf[c].dtype) for c in (LB.COL_EVENT_ID, LB.COL_RISK_TRACK_ID)} == {
        LB.COL_EVENT_ID: "int64", LB.COL_RISK_TRACK_ID: "int64"}
    s1 = lf[lf[LB.COL_SESSION] == S1].set_index(LB.COL_SAMPLED_IDX)
    assert len(s1) == 30 and set(s1[LB.COL_SPLIT]) == {"test"}
    assert s1.loc[[19, 22, 25, 29], "frame"].tolist() == [63, 73, 83, 97]
    assert s1.index[s1[LB.COL_RESPONSE] == "stop"].tolist() == [21, 22, 23, 24, 26, 27, 28, 29]
    assert s1.loc[[20, 21, 24, 25, 26, 29], LB.COL_EVENT_ID].tolist() == [-1, 7000, 7000, -1, 8700, 8700]
    assert s1.loc[[21, 22, 24, 25, 27], LB.COL_RISK_TRACK_ID].tolist() == [-1, 7, 9, 5, 3]
    assert s1.index[s1[LB.COL_TEST2]].tolist() == [22, 24, 27]
    assert s1.index[s1[LB.COL_TEST2_MID]].tolist() == [23, 24, 28]
    assert s1.index[s1[LB.COL_TEST2_DENSE]].tolist() == [22, 23, 24, 27, 28, 29]
    # the val session is flagged (as in the windows table), the train session never
    s2 = lf[lf[LB.COL_SESSION] == S2].set_index(LB.COL_SAMPLED_IDX)
    assert set(s2[LB.COL_SPLIT]) == {"val"} and s2.index[s2[LB.COL_TEST2]].tolist() == [23]
    s0 = lf[lf[LB.COL_SESSION] == S0]
    assert not s0[[LB.COL_TEST2, LB.COL_TEST2_MID, LB.COL_TEST2_DENSE]].to_numpy().any()
    assert s0.loc[s0[LB.COL_RISK_TRACK_ID] == 8, LB.COL_SAMPLED_IDX].tolist() == [28]


# ---------------------------------------------------------------- Table 1 on generated labels

def test_label_frames_sample_like_the_hdd_reader(tiny_release, tmp_path):
    from stages.sources.hdd import HddParams, ReleaseReader
    from tests.sources.localctx import make_env

    lf = label_frames(tiny_release)
    clips = ReleaseReader(HddParams(root=tiny_release), make_env(tmp_path / "wd", tmp_path), "synth",
                          tiny_release).clips()
    assert {c.session for c in clips} == set(lf[LB.COL_SESSION])
    for c in clips:  # 22 s sessions: one clip each
        mine = lf[lf[LB.COL_SESSION] == c.session]
        assert mine["frame"].tolist() == list(c.meta.sampled_source_frames)
        assert mine[LB.COL_TIMESTAMP_MS].tolist() == list(c.meta.sampled_timestamps_ms)
        assert set(mine[LB.COL_SPLIT]) == {c.split}


def test_table1_matches_a_recount_of_the_generated_tables(tiny_release):
    tabs = table1(tiny_release)
    ir = tabs["intention_response"]
    lf = label_frames(tiny_release)
    splits = {s: n for n, lst in _split_lists(tiny_release).items() for s in lst}
    ev = pd.read_parquet(os.path.join(tiny_release, HL.EVENTS_FILE))
    window_split = {"train": "train", "val": "val", "test": "test1"}
    # windows and stops per split, recounted from timestamps.csv and the stimulus events
    total, stop = {}, {}
    folders = {re.sub(r"\D", "", os.path.basename(d))[:12]: d
               for d in glob.glob(os.path.join(tiny_release, HL.SESSION_GLOB))}
    for sid, g in lf.groupby(LB.COL_SESSION):
        ts = pd.read_csv(os.path.join(folders[sid], HL.TIMESTAMPS_FILE))["timestamp_ms"]
        n = int(np.floor(ts.iloc[-1] / (1000 / 3) + 1e-9)) + 1  # samples from 0 to the last frame
        assert len(g) == n
        name = window_split[splits[sid]]
        total[name] = total.get(name, 0) + n - 19
        e = ev[(ev.session_id == sid) & (ev.layer == HL.LAYER_STIMULUS)]
        ann = np.round(g[LB.COL_TIMESTAMP_MS].to_numpy()[19:] * 0.03)
        covered = np.zeros(len(ann), bool)
        for s, t in zip(e.start_ms, e.end_ms):
            covered |= (ann >= int(s * 0.03 + 1e-6)) & (ann <= int(t * 0.03 + 1e-6))
        stop[name] = stop.get(name, 0) + int(covered.sum())
    for name in total:
        assert int(ir.loc[name].to_numpy().sum()) == total[name], name
        assert int(ir.loc[name, "stop"].sum()) == stop[name], name
    assert set(total) == {"train", "val", "test1"} and stop["train"] > 0
    # test2: exactly one frame per (stop event, risk object) of the test sessions, the first
    # Stop frame of that event at which the object carries the risk box
    w = lf[lf["window"]]
    test = w[w[LB.COL_SPLIT] == "test"]
    dense = test[(test[LB.COL_RESPONSE] == "stop") & test[LB.COL_CAUSE].isin(HL.TEST2_CAUSES)
                 & test["risk_box"] & (test[LB.COL_EVENT_ID] >= 0)]
    pair = [LB.COL_SESSION, LB.COL_EVENT_ID, LB.COL_RISK_TRACK_ID]
    firsts = dense.sort_values(LB.COL_SAMPLED_IDX).groupby(pair).head(1)
    picked = test[test[LB.COL_TEST2]]
    assert len(firsts) > 0
    assert sorted(zip(picked[LB.COL_SESSION], picked[LB.COL_SAMPLED_IDX])) == \
        sorted(zip(firsts[LB.COL_SESSION], firsts[LB.COL_SAMPLED_IDX]))
    assert not picked.duplicated(pair).any()
    by_cause = firsts.groupby(LB.COL_CAUSE).size()
    assert {c: int(by_cause.get(c, 0)) for c in HL.TEST2_CAUSES} == tabs["test2"].to_dict()
    # test2_dense: every test window with a Test2 cause and a risk box, Stop or not
    eligible = test[test[LB.COL_CAUSE].isin(HL.TEST2_CAUSES) & test["risk_box"]]
    assert int(tabs["test2_sets"]["test2_dense"].sum()) == len(eligible) >= len(firsts)
