"""The HTML report renders every table and figure from hand-made evaluation inputs."""
import base64
import re

import numpy as np
import pandas as pd

from schemas import evaluation as EV
from schemas import labels as LB
from schemas import scores as SC
from stages.evaluate import compute_tables
from stages.report import html as H
from tests.stages.evalrows import risk_rows, window_row


def _inputs():
    windows = pd.DataFrame([window_row("c1", 200, "crossing pedestrian", (0, 0, 100, 100)),
                            window_row("c1", 300, "congestion", (200, 0, 300, 100))])
    tracks = {1: (0, 0, 100, 100), 2: (200, 0, 300, 100), 3: (0, 0, 60, 100)}
    risk = pd.DataFrame(risk_rows("c1", 200, tracks, [0.9, 0.1, 0.3], [0.1, 0.2, 0.7])
                        + risk_rows("c1", 300, tracks, [0.8, 0.5, 0.1], [0.1, 0.9, 0.0]))
    rng = np.random.default_rng(0)
    p_go = rng.random(40)
    preds = pd.DataFrame({SC.COL_SESSION: "t", SC.COL_CLIP_ID: "t", SC.COL_WINDOW_END_FRAME: np.arange(40), SC.COL_SPLIT: "test1", SC.COL_RESPONSE: (p_go + rng.normal(0, 0.3, 40) < 0.5).astype(int),
                          SC.COL_P_GO: p_go, SC.COL_P_STOP: 1 - p_go,
                          SC.COL_INTENTION: rng.integers(0, 12, 40),
                          SC.COL_INTENTION_PROB: list(rng.dirichlet(np.ones(12), 40))})
    return risk, preds, windows


def test_report_has_every_table_and_figure():
    risk, preds, windows = _inputs()
    tables = compute_tables(risk, preds, windows, None, "droid")
    image = np.full((180, 320, 3), 90, np.uint8)
    got = []

    def frames(clip_id, idx):
        got.append((clip_id, idx))
        return image, np.array([0.5, 0.5])  # source 640x360 -> image 320x180

    report = H.build_report(tables, risk, preds, windows, frames, samples=2)
    doc = report.html
    for name in H.REPORT_TABLES:
        assert f'id="table-{name}"' in doc
    expected = {H.FIG_ACCURACY_CURVES, H.FIG_RESPONSE_PR, H.FIG_CONFUSION_RESPONSE, H.FIG_CONFUSION_INTENTION,
                f"{H.FIG_RISK_PREFIX}0", f"{H.FIG_RISK_PREFIX}1", f"{H.FIG_PICKS_PREFIX}0", f"{H.FIG_PICKS_PREFIX}1"}
    assert set(report.figures) == expected
    for name, png in report.figures.items():
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'id="fig-{name}"' in doc
    # figures are embedded, not linked: the report is one self-contained file
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', doc)
    assert len(embedded) == len(expected)
    assert base64.b64decode(embedded[0])[:4] == b"\x89PNG"
    assert got == [("c1", 20), ("c1", 30)]
    # Table 4 blocks per scenario, with n and intervals; a scenario without frames shows "—"
    assert 'id="table-droid_metrics-congestion"' in doc and "crossing vehicle: n = 0 frames" in doc
    # the Table 4 layout of one set: one row per method, scenario column groups
    droid = tables[EV.DROID_TABLE]
    layout = H.droid_paper_layout(droid[(droid[EV.COL_SPLIT] == EV.SPLIT_TEST) & (droid[EV.COL_SET] == "test2_dense")
                                        & (droid[EV.COL_SUBSET] == EV.SUBSET_ALL)])
    assert list(layout[EV.COL_METHOD]) == list(SC.METHODS)
    assert "congestion mAcc" in layout.columns and "all Acc@0.5" in layout.columns


def test_report_without_frames_or_test2_still_renders():
    risk, preds, windows = _inputs()
    empty_risk = risk.iloc[0:0]
    tables = compute_tables(empty_risk, preds, windows.iloc[0:0], None, "droid")
    report = H.build_report(tables, empty_risk, preds, None, None)
    assert "no scored Test2 window" in report.html
    assert H.FIG_RESPONSE_PR in report.figures


def test_sample_windows_are_evenly_spaced_and_deterministic():
    rows = []
    for f in range(10):
        rows += risk_rows("c1", 100 * f, {1: (0, 0, 1, 1)}, [0.5], [0.5])
    risk = pd.DataFrame(rows)
    picks = H.sample_windows(risk, 3)
    assert picks == [("c1", 0), ("c1", 400), ("c1", 900)]  # linspace 0, 4.5, 9 rounds half to even
    assert H.sample_windows(risk, 3) == picks
    assert LB.COL_CLIP_ID == SC.COL_CLIP_ID


def html_table(doc: str, table_id: str) -> pd.DataFrame:
    """The table with that id, read back with the standard library's HTML parser (cells as text)."""
    from html.parser import HTMLParser

    class Cells(HTMLParser):
        def __init__(self):
            super().__init__()
            self.inside, self.rows, self.cell = False, [], None

        def handle_starttag(self, tag, attrs):
            if tag == "table" and dict(attrs).get("id") == table_id:
                self.inside = True
            elif self.inside and tag == "tr":
                self.rows.append([])
            elif self.inside and tag in ("td", "th"):
                self.cell = ""

        def handle_endtag(self, tag):
            if tag == "table":
                self.inside = False
            elif self.inside and tag in ("td", "th"):
                self.rows[-1].append(self.cell)
                self.cell = None

        def handle_data(self, data):
            if self.cell is not None:
                self.cell += data

    parser = Cells()
    parser.feed(doc)
    assert parser.rows, f"no table {table_id!r}"
    return pd.DataFrame(parser.rows[1:], columns=parser.rows[0])


def test_a_page_per_session_lists_its_windows_and_each_methods_pick():
    from stages.report import sessions as sessions_report

    risk, preds, windows = _inputs()
    other = risk.copy()
    other[SC.COL_SESSION], other[SC.COL_CLIP_ID] = "s/2", "c2"
    risk = pd.concat([risk, other], ignore_index=True)
    report = H.build_report(compute_tables(risk, preds, windows, None, "droid"), risk, preds, windows, None)
    assert sorted(report.pages) == sorted([sessions_report.page_name(s) for s in risk[SC.COL_SESSION].unique()])
    assert sessions_report.page_name("s/2") == "session_s_2.html"
    for name in report.pages:
        assert f"href='{name}'" in report.html
    page = report.pages[sessions_report.page_name(risk[SC.COL_SESSION].iloc[0])]
    table = html_table(page, sessions_report.WINDOWS_TABLE_ID)
    table[SC.COL_WINDOW_END_FRAME] = table[SC.COL_WINDOW_END_FRAME].astype(int)
    assert table[SC.COL_WINDOW_END_FRAME].tolist() == [200, 300]
    # risk_rows: causation = go_removed, correlation = attention; track 1 / 2 have the largest
    # of each at frame 200, track 1 / 2 at frame 300 (tests/stages/evalrows.py)
    assert table[SC.METHOD_CAUSATION].str.split().str[0].tolist() == ["1", "1"]
    assert table[SC.METHOD_CORRELATION].str.split().str[0].tolist() == ["3", "2"]
    assert table[LB.COL_CAUSE].tolist() == ["crossing pedestrian", "congestion"]
    assert "c2" not in page


def test_fidelity_section_shows_each_interventions_statistics_with_intervals():
    from schemas import fidelity as FI

    risk, preds, windows = _inputs()
    tables = compute_tables(risk, preds, windows, None, "droid")
    without = H.build_report(tables, risk, preds, windows, None, samples=0)
    assert 'id="table-fidelity"' not in without.html and "no counterfactual clips" in without.html
    masking = {FI.SUMMARY_PAIRS: 7, FI.SUMMARY_MEAN_GO: 0.4, FI.SUMMARY_MEAN_GO + FI.SUMMARY_LO: 0.25,
               FI.SUMMARY_MEAN_GO + FI.SUMMARY_HI: 0.5, FI.SUMMARY_GAP: 0.125}
    removed = {FI.SUMMARY_PAIRS: 6, FI.SUMMARY_MEAN_GO: 0.75, FI.SUMMARY_GAP: None}
    summary = {FI.SUMMARY_FRAMES: 3, FI.SUMMARY_BASELINE_STOP: 0.667,
               FI.SUMMARY_INTERVENTIONS: {FI.INTERVENTION_MASKING: masking, FI.INTERVENTION_REMOVED_VIDEO: removed}}
    doc = H.build_report(tables, risk, preds, windows, None, samples=0, fidelity=summary).html
    section = re.search(r'<section id="table-fidelity">(.*?)</section>', doc).group(1)
    assert "3 Test2 frames, baseline predicts Stop on 0.667" in section
    rows = re.findall(r"<tr>(.*?)</tr>", section)
    cells = [re.findall(r"<t[dh]>(.*?)</t[dh]>", row) for row in rows]
    header = cells[0]
    by_name = {row[0]: dict(zip(header, row)) for row in cells[1:]}
    assert list(by_name) == [FI.INTERVENTION_MASKING, FI.INTERVENTION_REMOVED_VIDEO]
    assert by_name["masking"]["pairs"] == "7" and by_name["masking"]["mean_go"] == "0.400 [0.250, 0.500]"
    assert by_name["masking"][FI.SUMMARY_GAP] == "0.125"  # no interval where the summary has none
    assert by_name[FI.INTERVENTION_REMOVED_VIDEO][FI.SUMMARY_GAP] == "—"
    assert by_name[FI.INTERVENTION_REMOVED_VIDEO][FI.SUMMARY_PICKS_RISK] == "—"  # a statistic it lacks
