"""The Test2 protocol through the real `labels` stage: one frame per (Stop event, risk object),
exactly the frames `pipeline synth --stats` and `pipeline stats` count, whether a session is
one clip or cut into several."""
from __future__ import annotations

import os

import pandas as pd
import pytest

from pipeline.api import Project
from schemas import hdd_layout as HL
from schemas import labels as LB
from stages.sources.cli import stats_frame
from stages.synth.stats import table1

SYNTH = {"kind": "synth", "sessions": 5, "seed": 2, "size": [160, 90], "fps": 10, "duration": 45,
         "test_fraction": 0.4, "val_fraction": 0.2, "counterfactual": False}


def _labels(tmp, clip_seconds):
    raw = {"store": str(tmp / f"store{clip_seconds}"), "workdir": str(tmp / "work"),
           "sources": {"demo": {**SYNTH, "clip_seconds": clip_seconds}}, "stages": {}}
    project = Project.from_dict(raw, base_dir=str(tmp))
    report = project.run(only=("labels",), scheduler="sync")
    assert report.ok, report.failures
    clips = project.clips()
    windows = pd.concat([project.reader("labels", c.clip_id).table(LB.WINDOWS_TABLE).to_pandas() for c in clips],
                        ignore_index=True)
    root = os.path.dirname(os.path.dirname(clips[0].meta.ground_truth_dir))
    return clips, windows, root


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("test2")
    return {seconds: _labels(tmp, seconds) for seconds in (120, 12)}


def _flagged(windows, col):
    w = windows[windows[col].astype(bool)]
    return sorted(zip(w[LB.COL_SESSION], w[LB.COL_WINDOW_END_FRAME]))


@pytest.mark.slow
def test_labels_count_what_synth_stats_counts(runs):
    clips, windows, root = runs[120]
    stats = table1(root)
    test = windows[windows[LB.COL_SPLIT] == LB.SPLIT_TEST1]
    assert int(test[LB.COL_TEST2].sum()) > 0
    for name, col in LB.TEST2_SETS.items():
        by_cause = test[test[col]].groupby(LB.COL_CAUSE).size()
        for cause in HL.TEST2_CAUSES:
            assert int(by_cause.get(cause, 0)) == int(stats["test2_sets"][name][cause]), (name, cause)
    # `pipeline stats` (Table 1 from the labels artifacts) shows the same Test2 rows
    frame = stats_frame(windows)
    for cause in HL.TEST2_CAUSES:
        assert frame.loc[("Test2", cause.title()), "STP"] == int(stats["test2"][cause])
    # val sessions carry their own flags (for tuning), train sessions none
    assert windows[windows[LB.COL_SPLIT] == LB.SPLIT_VAL][LB.COL_TEST2_DENSE].any()
    assert not windows[windows[LB.COL_SPLIT] == LB.SPLIT_TRAIN][list(LB.TEST2_SETS.values())].any().any()


@pytest.mark.slow
def test_one_frame_per_event_and_risk_object_the_first_one(runs):
    _, windows, _ = runs[120]
    flagged = windows[windows[LB.COL_TEST2]]
    pair = [LB.COL_SESSION, LB.COL_EVENT_ID, LB.COL_RISK_TRACK_ID]
    assert not flagged.duplicated(pair).any()
    assert (flagged[LB.COL_RESPONSE] == LB.RESPONSE_STOP).all() and (flagged[LB.COL_EVENT_ID] >= 0).all()
    dense = windows[windows[LB.COL_TEST2_DENSE] & (windows[LB.COL_RESPONSE] == LB.RESPONSE_STOP)]
    firsts = dense.sort_values(LB.COL_WINDOW_END_FRAME).groupby(pair).head(1)
    assert _flagged(firsts, LB.COL_TEST2) == _flagged(flagged, LB.COL_TEST2)
    mids = windows[windows[LB.COL_TEST2_MID]]
    assert len(mids) == len(flagged) and not mids.duplicated(pair).any()


@pytest.mark.slow
def test_sessions_cut_into_clips_flag_the_same_frames(runs):
    single_clips, single, _ = runs[120]
    multi_clips, multi, _ = runs[12]
    assert len(multi_clips) > len(single_clips)  # 45 s sessions in 12 s clips
    for col in (LB.COL_TEST2, LB.COL_TEST2_MID, LB.COL_TEST2_DENSE):
        assert _flagged(multi, col) == _flagged(single, col), col
    key = [LB.COL_SESSION, LB.COL_WINDOW_END_FRAME]
    a = single.set_index(key).sort_index()
    b = multi.set_index(key).sort_index()
    assert a.index.equals(b.index)
    for col in (LB.COL_EVENT_ID, LB.COL_RESPONSE, LB.COL_RESPONSE_NEXT, LB.COL_EGO_SPEED):
        pd.testing.assert_series_equal(a[col], b[col], check_names=False)
