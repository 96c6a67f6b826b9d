"""`pipeline stats` Table 1 from windows tables: Train / Val / Test1 rows, Test2 of the test sessions,
the totals of the three Test2 sets, and windows tables written before the set columns existed."""
from __future__ import annotations

import pandas as pd

from schemas import labels as LB
from stages.sources.cli import format_stats, stats_frame, totals_of_test2_sets


def _windows(tmp_path, rows, drop=()):
    """A windows table from (split, intention, response, cause, test2, test2_mid, test2_dense) rows,
    round-tripped through Parquet like a labels artifact."""
    cols = [LB.COL_SPLIT, LB.COL_INTENTION, LB.COL_RESPONSE, LB.COL_CAUSE, LB.COL_TEST2, LB.COL_TEST2_MID,
            LB.COL_TEST2_DENSE]
    df = pd.DataFrame(rows, columns=cols).astype({LB.COL_INTENTION: "int8", LB.COL_RESPONSE: "int8"})
    path = tmp_path / "windows.parquet"
    df.drop(columns=list(drop)).to_parquet(path, index=False)
    return pd.read_parquet(path)


ROWS = [
    # split, intention, response, cause, test2, mid, dense
    ("train", 0, 0, "none", False, False, False),
    ("train", 2, 1, "congestion", False, False, False),
    ("val", 0, 1, "crossing vehicle", True, True, True),      # val windows carry flags: not Test2 of Table 1
    ("val", 3, 0, "none", False, False, False),
    ("val", 3, 0, "none", False, False, False),
    ("test1", 0, 1, "congestion", True, False, True),
    ("test1", 0, 1, "congestion", False, True, True),
    ("test1", 0, 1, "congestion", False, False, True),
    ("test1", 1, 1, "crossing pedestrian", True, True, True),
    ("test1", 1, 0, "none", False, False, False),
    ("test1", -1, -1, "none", False, False, False),              # unlabelled: not counted
]


def test_rows_train_val_test1_and_test2_of_test_sessions(tmp_path):
    w = _windows(tmp_path, ROWS)
    t = stats_frame(w)
    assert list(t.index) == [("Train", ""), ("Val", ""), ("Test1", ""), ("Test2", "Congestion"),
                             ("Test2", "Crossing Pedestrian"), ("Test2", "Crossing Vehicle"),
                             ("Test2", "Parked Vehicle"), ("Test2", "All")]
    assert t.loc[("Train", ""), ["BG", "LT", "STP", "G"]].tolist() == [1, 1, 1, 1]
    assert t.loc[("Val", ""), ["BG", "RT", "STP", "G"]].tolist() == [1, 2, 1, 2]
    assert t.loc[("Test1", ""), ["BG", "IP", "STP", "G"]].tolist() == [3, 2, 4, 1]
    assert t.loc[("Test2", "Congestion"), "STP"] == 1
    assert t.loc[("Test2", "Crossing Pedestrian"), ["IP", "STP"]].tolist() == [1, 1]
    assert t.loc[("Test2", "Crossing Vehicle")].sum() == 0  # only the val window has it
    assert t.loc[("Test2", "All"), "STP"] == 2
    assert totals_of_test2_sets(w) == {"test2": 2, "test2_mid": 2, "test2_dense": 4}
    text = format_stats(t, "source 'demo': 11 windows", unlabelled=1, totals=totals_of_test2_sets(w))
    lines = text.splitlines()
    assert lines[0] == "source 'demo': 11 windows"
    assert [ln.split()[0] for ln in lines[3:11]] == ["Train", "Val", "Test1"] + ["Test2"] * 5
    assert lines[4].split()[-2:] == ["1", "2"]  # Val: STP, G
    assert "Test2 sets (test sessions): test2 2, test2_mid 2, test2_dense 4;" in text
    assert "1 windows without labels (not counted)." in text


def test_windows_tables_without_the_new_columns(tmp_path):
    w = _windows(tmp_path, ROWS, drop=(LB.COL_TEST2_MID, LB.COL_TEST2_DENSE))
    assert totals_of_test2_sets(w) == {"test2": 2, "test2_mid": 0, "test2_dense": 0}
    old = _windows(tmp_path, [r for r in ROWS if r[0] != "val"], drop=(LB.COL_TEST2_MID, LB.COL_TEST2_DENSE))
    t = stats_frame(old)
    assert t.loc[("Val", "")].sum() == 0 and t.loc[("Test2", "All"), "STP"] == 2
    assert "test2_dense 0" in format_stats(t, "x", totals=totals_of_test2_sets(old))
