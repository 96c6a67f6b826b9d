"""Evaluate-stage tables on hand-made score/label tables (expected values worked out by hand)."""
import os

import numpy as np
import pandas as pd
import pytest

from schemas import evaluation as EV
from schemas import labels as LB
from schemas import report as RP
from schemas import scores as SC
from schemas.hdd_layout import TEST2_CAUSES
from stages.evaluate import (
    EvaluateParams,
    agreement_table,
    compute_tables,
    confusion_table,
    frame_results,
    response_table,
    set_frames,
)
from tests.stages.evalrows import prediction_rows, risk_rows, window_row

GT_A = (0, 0, 100, 100)
GT_B = (200, 0, 300, 100)


@pytest.fixture
def tables():
    """Four test2 frames of three events (+ excluded windows, + one val frame):
    W200 crossing pedestrian: causation right (IoU 1); correlation picks an IoU of exactly 0.5.
    W300 congestion: causation wrong; correlation's favourite (track 2, the GT) is no
         candidate, so its pick is track 1 (wrong); no candidate matches: ceiling 0.
    W400 parked vehicle: not scored -> a miss for every method; no candidates.
    W700 congestion, same event as W300: causation picks IoU 1/3 (wrong), correlation IoU 1."""
    windows = pd.DataFrame([
        window_row("c1", 200, "crossing pedestrian", GT_A, event=1000),
        window_row("c1", 300, "congestion", GT_B, event=2000),
        window_row("c1", 400, "parked vehicle", (0, 0, 50, 50), event=3000),
        window_row("c1", 500, "sign", GT_A, event=4000),                  # not one of the four scenarios
        window_row("c1", 600, "congestion", (np.nan,) * 4, event=5000),  # no GT box
        window_row("c1", 700, "congestion", GT_B, event=2000),
        window_row("c1", 800, "congestion", GT_B, event=6000, test2=False, mid=False, dense=True),
        window_row("v1", 200, "crossing pedestrian", GT_A, event=1000, split=LB.SPLIT_VAL, session="v"),
    ])
    risk = pd.DataFrame(
        risk_rows("c1", 200, {1: GT_A, 2: GT_B, 3: (0, 0, 50, 100)}, [0.9, 0.1, 0.3], [0.1, 0.2, 0.7])
        + risk_rows("c1", 300, {1: GT_A, 2: GT_B, 3: (0, 0, 60, 100)}, [0.8, 0.5, 0.1], [0.1, 0.9, 0.0],
                    candidate=[True, False, True])
        + risk_rows("c1", 700, {4: GT_B, 5: (250, 0, 350, 100)}, [0.3, 0.6], [0.7, 0.2], go_baseline=0.7)
        + risk_rows("v1", 200, {1: GT_A}, [0.9], [0.1], split=LB.SPLIT_VAL))
    preds = pd.DataFrame(prediction_rows([("c1", 200, 0.2), ("c1", 300, 0.2), ("c1", 400, 0.3),
                                          ("c1", 700, 0.7)]))
    return risk, windows, preds


def _droid(tables, **where):
    risk, windows, preds = tables
    out = compute_tables(risk, preds, windows, None, "droid", EvaluateParams(bootstrap=200))
    d = out[EV.DROID_TABLE]
    for k, v in {"split": EV.SPLIT_TEST, "set": EV.SET_DEFAULT, "subset": EV.SUBSET_ALL, **where}.items():
        d = d[d[k] == v]
    return d.set_index([EV.COL_METHOD, EV.COL_SCENARIO]), out


def test_set_frames_select_split_set_cause_and_box(tables):
    _, windows, _ = tables
    test2 = set_frames(windows, EV.SPLIT_TEST, "test2")
    assert list(test2[LB.COL_WINDOW_END_FRAME]) == [200, 300, 400, 700]
    assert test2["event_key"].nunique() == 3  # 300 and 700 are one event
    assert list(set_frames(windows, EV.SPLIT_TEST, "test2_dense")[LB.COL_WINDOW_END_FRAME]) == [200, 300, 400,
                                                                                                700, 800]
    assert list(set_frames(windows, EV.SPLIT_VAL, "test2")[LB.COL_CLIP_ID]) == ["v1"]


def test_a_set_the_clip_did_not_score_is_left_out_not_counted_as_misses(tables):
    risk, windows, preds = tables
    scored_test2_only = {"c1": ("test2", 30), "v1": ("test2", 30)}
    assert len(set_frames(windows, EV.SPLIT_TEST, "test2_dense", scored_test2_only)) == 0
    assert list(set_frames(windows, EV.SPLIT_TEST, "test2_mid", scored_test2_only)[LB.COL_WINDOW_END_FRAME]) \
        == list(set_frames(windows, EV.SPLIT_TEST, "test2_mid")[LB.COL_WINDOW_END_FRAME])
    dense = {"c1": ("test2_dense", 0), "v1": ("all", 0)}
    assert len(set_frames(windows, EV.SPLIT_TEST, "test2_dense", dense)) == 5
    out = compute_tables(risk, preds, windows, None, "droid", EvaluateParams(bootstrap=50), scored_test2_only)
    droid = out[EV.DROID_TABLE]
    assert (droid[EV.COL_SET] == "test2_dense").sum() == 0 or \
        (droid.loc[droid[EV.COL_SET] == "test2_dense", EV.COL_WINDOWS] == 0).all()


def test_accuracy_counts_misses_and_uses_strictly_greater_iou(tables):
    d, _ = _droid(tables)
    cau, cor = SC.METHOD_CAUSATION, SC.METHOD_CORRELATION
    assert d.loc[(cau, "all"), EV.COL_WINDOWS] == 4 and d.loc[(cau, "all"), EV.COL_EVENTS] == 3
    assert d.loc[(cau, "all"), EV.COL_ACC_50] == pytest.approx(0.25)   # only W200
    assert d.loc[(cau, "all"), EV.COL_MACC] == pytest.approx(0.25)
    # correlation: W200 IoU exactly 0.5 is wrong at 0.5; W700 IoU 1 right everywhere
    assert d.loc[(cor, "crossing pedestrian"), EV.COL_ACC_50] == 0.0
    assert d.loc[(cor, "congestion"), EV.COL_MACC] == pytest.approx(0.5)
    assert d.loc[(cau, "congestion"), EV.COL_MACC] == 0.0
    assert d.loc[(cau, "parked vehicle"), EV.COL_MACC] == 0.0 and d.loc[(cau, "parked vehicle"), EV.COL_WINDOWS] == 1
    # a scenario without frames is undefined, never 0
    assert d.loc[(cau, "crossing vehicle"), EV.COL_WINDOWS] == 0
    assert np.isnan(d.loc[(cau, "crossing vehicle"), EV.COL_MACC])


def test_ceiling_chance_candidates_and_normalised_score(tables):
    d, _ = _droid(tables)
    cau, cor = SC.METHOD_CAUSATION, SC.METHOD_CORRELATION
    cong = d.loc[(cor, "congestion")]
    # W300: candidates 1, 3 both miss -> ceiling 0, chance 0; W700: 4 hits, 5 misses -> ceiling 1, chance 1/2
    assert cong["ceiling_macc"] == pytest.approx(0.5) and cong["chance_macc"] == pytest.approx(0.25)
    assert cong["norm_macc"] == pytest.approx(1.0)                       # (0.5 - 0.25) / (0.5 - 0.25)
    assert d.loc[(cau, "congestion"), "norm_macc"] == pytest.approx(-1.0)  # (0 - 0.25) / 0.25
    ped = d.loc[(cau, "crossing pedestrian")]
    # W200 candidates IoU 1, 0, 0.5: ceiling 1, chance 1/3 at every threshold
    assert ped["ceiling_50"] == 1.0 and ped["chance_75"] == pytest.approx(1 / 3)
    assert np.isnan(d.loc[(cau, "parked vehicle"), "norm_macc"])          # ceiling = chance = 0
    assert d.loc[(cau, "all"), EV.COL_CANDIDATES] == pytest.approx((3 + 2 + 0 + 2) / 4)


def test_predicted_stop_subset_uses_the_models_own_prediction(tables):
    d, _ = _droid(tables, subset=EV.SUBSET_PREDICTED_STOP)
    # P(go) 0.2, 0.2, 0.3 (prediction table, W400 unscored), 0.7 -> W700 leaves
    assert d.loc[(SC.METHOD_CAUSATION, "all"), EV.COL_WINDOWS] == 3
    assert d.loc[(SC.METHOD_CAUSATION, "all"), EV.COL_ACC_50] == pytest.approx(1 / 3)
    assert d.loc[(SC.METHOD_CORRELATION, "all"), EV.COL_ACC_50] == 0.0


def test_intervals_bracket_the_estimate_and_paired_differences(tables):
    d, out = _droid(tables)
    row = d.loc[(SC.METHOD_CAUSATION, "all")]
    assert row[EV.COL_MACC + EV.LO] <= row[EV.COL_MACC] <= row[EV.COL_MACC + EV.HI]
    assert row[EV.COL_MACC + EV.LO] < row[EV.COL_MACC + EV.HI]
    one_event = d.loc[(SC.METHOD_CAUSATION, "parked vehicle")]
    assert np.isnan(one_event[EV.COL_MACC + EV.LO])  # one event: nothing to resample
    paired = out[EV.PAIRED_TABLE]
    p = paired[(paired[EV.COL_SPLIT] == EV.SPLIT_TEST) & (paired[EV.COL_SET] == EV.SET_DEFAULT)
               & (paired[EV.COL_SUBSET] == EV.SUBSET_ALL) & (paired[EV.COL_SCENARIO] == "all")
               & (paired[EV.COL_METHOD] == SC.METHOD_CAUSATION)].set_index(EV.COL_BASELINE)
    # causation - correlation per frame: +1 (W200), 0, 0, -1 (W700) -> 0
    assert p.loc[SC.METHOD_CORRELATION, "diff_acc_50"] == pytest.approx(0.0)
    assert p.loc[SC.METHOD_CORRELATION, "diff_acc_50_lo"] < 0 < p.loc[SC.METHOD_CORRELATION, "diff_acc_50_hi"]
    # against itself-ranked placebo twin: identical picks -> a zero-width interval at 0
    assert p.loc[SC.METHOD_CAUSATION_PLACEBO, ["diff_macc", "diff_macc_lo", "diff_macc_hi"]].tolist() == [0, 0, 0]
    # same seed, same intervals
    risk, windows, preds = tables
    again = compute_tables(risk, preds, windows, None, "droid", EvaluateParams(bootstrap=200))[EV.PAIRED_TABLE]
    pd.testing.assert_frame_equal(paired, again)


def test_attention_read_outs_are_paired_with_the_model_free_rules_only(tables):
    _, out = _droid(tables)
    paired = out[EV.PAIRED_TABLE]
    main = paired[(paired[EV.COL_SPLIT] == EV.SPLIT_TEST) & (paired[EV.COL_SET] == EV.SET_DEFAULT)
                  & (paired[EV.COL_SUBSET] == EV.SUBSET_ALL) & (paired[EV.COL_SCENARIO] == EV.SCENARIO_ALL)]
    cor = main[main[EV.COL_METHOD] == SC.METHOD_CORRELATION].set_index(EV.COL_BASELINE)
    assert set(cor.index) == {SC.METHOD_RANDOM, SC.METHOD_NEAREST, SC.METHOD_LARGEST_BOX, SC.METHOD_HOLE_VOLUME}
    # the rules pick by track order: W200 track 1 (IoU 1, right), W300 track 1 (wrong), W700 track 4 (right);
    # correlation is wrong on W200 (IoU exactly 0.5), the same elsewhere -> -1, 0, 0 (W400 unscored), 0
    big = cor.loc[SC.METHOD_LARGEST_BOX]
    assert big[EV.COL_DIFF_ACC_50] == pytest.approx(-0.25) and big[EV.COL_DIFF_MACC] == pytest.approx(-0.25)
    assert big[EV.COL_DIFF_MACC + EV.LO] <= -0.25 <= big[EV.COL_DIFF_MACC + EV.HI]
    assert big[EV.COL_WINDOWS] == 4 and big[EV.COL_EVENTS] == 3
    # causation keeps its one row against correlation, and the mean read-out gets no read-out rows of its own
    assert not (main[EV.COL_METHOD] == SC.METHOD_CORRELATION_MEAN).any()
    assert len(main[(main[EV.COL_METHOD] == SC.METHOD_CAUSATION)
                    & (main[EV.COL_BASELINE] == SC.METHOD_CORRELATION)]) == 1


def test_val_split_is_reported_separately(tables):
    d, _ = _droid(tables, split=EV.SPLIT_VAL)
    assert d.loc[(SC.METHOD_CAUSATION, "all"), EV.COL_WINDOWS] == 1
    assert d.loc[(SC.METHOD_CAUSATION, "all"), EV.COL_MACC] == 1.0  # IoU 1 > every threshold up to 0.95


def test_agreement_against_counterfactual(tables):
    risk, windows, preds = tables
    cf = pd.DataFrame({
        LB.COL_CLIP_ID: "c1", LB.COL_WINDOW_END_FRAME: [200, 200, 300, 300, 700],
        LB.COL_INSTANCE_ID: [10, 11, 10, 12, 13], LB.COL_CLASS: "person",
        "x1": [0, 200, 0, 200, 200], "y1": 0, "x2": [100, 300, 100, 300, 300], "y2": 100,
        LB.COL_CAUSAL: [True, True, False, True, False]})
    results = {(EV.SPLIT_TEST, "test2"): frame_results(risk, preds, set_frames(windows, EV.SPLIT_TEST, "test2"))}
    out = agreement_table(risk, results, cf, "droid").set_index([EV.COL_METHOD, EV.COL_PREDICTED_SET])
    cau = out.loc[(SC.METHOD_CAUSATION, EV.PREDICTED_SET_TOP_K)]
    # W200 (2 causal), W300 (1 causal); W700 has none; W400 has no counterfactual rows
    assert cau[EV.COL_WINDOWS] == 2 and cau[EV.COL_NO_CAUSAL] == 1 and cau[EV.COL_MULTI_CAUSAL] == 1
    assert cau[EV.COL_TOP1] == 0.5  # right on 200 (track 1), wrong on 300 (track 1 is not causal there)
    # top-k candidates: W200 k=2 -> {1, 3}: track 1 hits; W300 k=1 -> {1}: miss. 1 of 3 predicted, 1 of 3 causal
    assert cau[EV.COL_PRECISION] == pytest.approx(1 / 3) and cau[EV.COL_RECALL] == pytest.approx(1 / 3)
    flip = out.loc[(SC.METHOD_CAUSATION, EV.PREDICTED_SET_GO_FLIP)]
    # baseline 0.2: go_removed >= 0.5 flips -> W200 {1}, W300 {1} (2 is no candidate): 1 hit of 2 predicted
    assert flip[EV.COL_PRECISION] == 0.5 and flip[EV.COL_RECALL] == pytest.approx(1 / 3)
    # correlation's pick on W300 is track 1 (its favourite, track 2, is no candidate): top-1 1/2 ... on W200 track 3
    assert out.loc[(SC.METHOD_CORRELATION, EV.PREDICTED_SET_TOP_K)][EV.COL_TOP1] == 0.0


def test_go_flip_needs_a_stop_baseline():
    from stages.metrics.droid import go_flip

    base = np.array([0.2, 0.2, 0.6, 0.6, 0.49])
    removed = np.array([0.5, 0.49, 0.9, 0.4, 0.51])
    assert go_flip(base, removed).tolist() == [True, False, False, False, True]


def test_response_table_model_rows_and_kinematics_fitted_on_val():
    windows = pd.DataFrame(
        [window_row("v", f, "none", (np.nan,) * 4, split=LB.SPLIT_VAL, response=r, speed=s, accel=0.0,
                    test2=False) for f, r, s in ((10, 1, 0.0), (20, 1, 1.0), (30, 0, 10.0), (40, 0, 12.0))]
        + [window_row("t", f, "none", (np.nan,) * 4, response=r, response_next=n, speed=s, accel=0.0, test2=False)
           for f, r, n, s in ((10, 0, 0, 11.0), (20, 0, 1, 9.0), (30, 1, 1, 0.5), (40, 1, 1, 0.2))])
    preds = pd.DataFrame(prediction_rows([("t", 10, 0.9), ("t", 20, 0.4), ("t", 30, 0.3), ("t", 40, 0.8)])
                         + prediction_rows([("v", 10, 0.5)], split=LB.SPLIT_VAL))
    preds[SC.COL_RESPONSE] = [0, 0, 1, 1, 1]
    out = response_table(preds, windows, "droid").set_index([EV.COL_SPLIT, EV.COL_METHOD, EV.COL_LABEL_OFFSET])
    model = out.loc[(EV.SPLIT_TEST, EV.RESPONSE_METHOD_MODEL, 0)]
    assert model[EV.COL_WINDOWS] == 4
    assert model[EV.COL_MICRO_ACCURACY] == 0.5 and model[EV.COL_MACRO_ACCURACY] == 0.5
    assert model[EV.COL_PERPLEXITY] == pytest.approx(-np.mean(np.log([0.9, 0.4, 0.7, 0.2])))
    assert model[EV.COL_STOP_AUC] == pytest.approx(0.75)  # stop 0.7, 0.2 vs go 0.1, 0.6: 3 of 4 pairs ordered
    nxt = out.loc[(EV.SPLIT_TEST, EV.RESPONSE_METHOD_MODEL, 1)]  # labels 0 1 1 1
    assert nxt[EV.COL_MICRO_ACCURACY] == pytest.approx(0.75)
    # stop iff slow on val (0, 1 m/s stop; 10, 12 go): on test 11, 9 go and 0.5, 0.2 stop
    kin = out.loc[(EV.SPLIT_TEST, EV.RESPONSE_METHOD_KINEMATICS, 0)]
    assert kin[EV.COL_MICRO_ACCURACY] == 1.0 and kin[EV.COL_STOP_AUC] == 1.0 and kin[EV.COL_WINDOWS] == 4
    assert out.loc[(EV.SPLIT_VAL, EV.RESPONSE_METHOD_MODEL, 0), EV.COL_WINDOWS] == 1
    c = confusion_table(preds)
    resp = c[c[EV.COL_TASK] == EV.TASK_RESPONSE].set_index([EV.COL_TRUE, EV.COL_PRED])[EV.COL_COUNT]
    assert resp.loc[(0, 0)] == 1 and resp.loc[(0, 1)] == 1 and resp.loc[(1, 0)] == 1 and resp.loc[(1, 1)] == 1


def test_placebo_table_means(tables):
    risk, windows, preds = tables
    risk = risk.copy()
    # W200 candidates: go_placebo 0.3, 0.2, NaN (none placed); baseline 0.2
    sel = (risk[SC.COL_CLIP_ID] == "c1") & (risk[SC.COL_WINDOW_END_FRAME] == 200)
    risk.loc[sel, SC.COL_GO_PLACEBO] = np.tile([0.3, 0.2, np.nan], len(SC.METHODS))
    out = compute_tables(risk, preds, windows, None, "droid", EvaluateParams(bootstrap=50))[EV.PLACEBO_TABLE]
    row = out[(out[EV.COL_SPLIT] == EV.SPLIT_TEST) & (out[EV.COL_SET] == EV.SET_DEFAULT)].iloc[0]
    assert row[EV.COL_CANDIDATES] == 7 and row[EV.COL_PLACEBOS] == 2
    assert row[EV.COL_MEAN_PLACEBO_DELTA] == pytest.approx(0.05)       # (0.1 + 0.0) / 2
    # deltas of the 7 candidates: 0.7 -0.1 0.1 | 0.6 -0.1 | -0.4 -0.1
    assert row[EV.COL_MEAN_DELTA] == pytest.approx((0.7 - 0.1 + 0.1 + 0.6 - 0.1 - 0.4 - 0.1) / 7)


# ---------------------------------------------------------------- end to end on SynthHDD ----
# The shared `synth_e2e` run (tests/stages/conftest.py): synth -> perception (sim backends)
# -> graphs -> train (mobile) -> score -> evaluate; then `pipeline report` on the same store.


@pytest.mark.slow
def test_e2e_protocol_tables_on_synthhdd(synth_e2e):
    """Structure, not model quality (claims about methods live in bench/ with intervals):
    every table has both splits and every set; n of test2 = the Table-1 count = one frame per
    (event, risk object); accuracies never exceed the perception ceiling; the kinematics rows
    are fitted; the placebo ran."""
    from stages.sources.cli import collect_windows, stats_frame
    from stages.synth.stats import table1

    project = synth_e2e.project
    evaluation = project.reader("evaluate")
    droid = evaluation.table(EV.DROID_TABLE).to_pandas()
    assert set(droid[EV.COL_SPLIT]) == set(EV.SPLITS) and set(droid[EV.COL_SET]) == set(LB.TEST2_SETS)
    main = droid[(droid[EV.COL_SPLIT] == EV.SPLIT_TEST) & (droid[EV.COL_SET] == EV.SET_DEFAULT)
                 & (droid[EV.COL_SUBSET] == EV.SUBSET_ALL)].set_index([EV.COL_METHOD, EV.COL_SCENARIO])
    n_all = int(main.loc[(SC.METHOD_CAUSATION, EV.SCENARIO_ALL), EV.COL_WINDOWS])
    assert n_all > 0
    # the evaluated set is exactly what Table 1 counts, from the labels and from the release
    windows = collect_windows(project)[0]["demo"]
    table = stats_frame(windows)
    clip = project.clips()[0]
    release = table1(os.path.dirname(os.path.dirname(clip.meta.ground_truth_dir)))
    for cause in TEST2_CAUSES:
        n = int(main.loc[(SC.METHOD_CAUSATION, cause), EV.COL_WINDOWS])
        assert n == table.loc[("Test2", cause.title()), "STP"] == int(release["test2"][cause]), cause
    test2 = windows[windows[LB.COL_TEST2] & (windows[LB.COL_SPLIT] == LB.SPLIT_TEST1)]
    assert len(test2) == n_all and not test2.duplicated([LB.COL_SESSION, LB.COL_EVENT_ID,
                                                         LB.COL_RISK_TRACK_ID]).any()
    ok = main[main[EV.COL_WINDOWS] > 0]
    for col, ceiling in zip(EV.ACCURACY_COLUMNS, EV.CEILING_COLUMNS):
        assert (ok[col] <= ok[ceiling] + 1e-9).all() and (ok[EV.CHANCE_COLUMNS[0]] <= ok["ceiling_50"] + 1e-9).all()
    assert (ok[EV.COL_MACC + EV.LO] <= ok[EV.COL_MACC] + 1e-9).all()
    response = evaluation.table(EV.RESPONSE_TABLE).to_pandas().set_index(
        [EV.COL_SPLIT, EV.COL_METHOD, EV.COL_LABEL_OFFSET])
    for method in EV.RESPONSE_METHODS:
        for offset in (0, 1):
            row = response.loc[(EV.SPLIT_TEST, method, offset)]
            assert row[EV.COL_WINDOWS] > 0 and np.isfinite(row[EV.COL_STOP_AUC]), (method, offset)
    placebo = evaluation.table(EV.PLACEBO_TABLE).to_pandas()
    mine = placebo[(placebo[EV.COL_SPLIT] == EV.SPLIT_TEST) & (placebo[EV.COL_SET] == EV.SET_DEFAULT)].iloc[0]
    assert mine[EV.COL_PLACEBOS] > 0 and np.isfinite(mine[EV.COL_MEAN_PLACEBO_DELTA])
    agreement = evaluation.table(EV.AGREEMENT_TABLE).to_pandas()
    assert len(agreement) == (len(SC.METHODS) + 1) * len(EV.SPLITS) * len(LB.TEST2_SETS)
    frame_level = evaluation.table(EV.FRAME_LEVEL_TABLE).to_pandas()
    assert (frame_level[frame_level[EV.COL_SPLIT] == EV.SPLIT_TEST][EV.COL_WINDOWS] > 0).all()
    # the summary prints the paper's tables with n beside every number
    from stages.results import summary_text
    text = summary_text(project)
    assert "Table 2" in text and "Table 4" in text and f"all: n = {n_all} frames" in text


@pytest.mark.slow
def test_e2e_report_has_every_table_and_figure(synth_e2e):
    from stages.report import html as H

    project = synth_e2e.project
    drawn = project.reader("report")
    doc = drawn.open(RP.REPORT_FILE).read().decode()
    for name in H.REPORT_TABLES:
        assert f'id="table-{name}"' in doc
    for name in (H.FIG_ACCURACY_CURVES, H.FIG_RESPONSE_PR, H.FIG_CONFUSION_RESPONSE, H.FIG_CONFUSION_INTENTION,
                 f"{H.FIG_RISK_PREFIX}0", f"{H.FIG_PICKS_PREFIX}0"):
        assert f'id="fig-{name}"' in doc
        assert drawn.exists(f"{RP.FIGURE_PREFIX}{name}.png")
    # evaluate computes, it draws nothing
    evaluation = project.reader("evaluate")
    assert not [f for f in evaluation.manifest["files"] if f.endswith((".png", ".html"))]


@pytest.mark.slow
def test_e2e_risk_scores_read_back_in_duckdb(synth_e2e):
    import duckdb

    project = synth_e2e.project
    con = duckdb.connect()
    for clip_id, reader in project.readers("score").items():
        path = reader.local_path(f"{SC.RISK_SCORES_TABLE}.parquet")
        cols = [r[0] for r in con.execute(f"DESCRIBE SELECT * FROM read_parquet('{path}')").fetchall()]
        assert cols[: len(SC.RISK_SCORES_COLUMNS)] == list(SC.RISK_SCORES_COLUMNS)
        bad = con.execute(f"SELECT count(*) FROM read_parquet('{path}') WHERE "
                          "x2 < x1 OR y2 < y1 OR x1 < -1 OR x2 > 321 * 4 OR rank < 1").fetchone()[0]
        assert bad == 0
        # rank 1 is a candidate in every (window, method) that has one
        misranked = con.execute(
            f"SELECT count(*) FROM (SELECT window_end_frame, method, bool_or(candidate) AS any_cand, "
            f"bool_or(rank = 1 AND candidate) AS top_cand FROM read_parquet('{path}') "
            "GROUP BY window_end_frame, method) WHERE any_cand AND NOT top_cand").fetchone()[0]
        assert misranked == 0
    everything = project.reader("evaluate").local_path(f"{EV.RISK_SCORES_ALL_TABLE}.parquet")
    n = con.execute(f"SELECT count(DISTINCT clip_id) FROM read_parquet('{everything}')").fetchone()[0]
    assert n == len(project.readers("score"))


@pytest.mark.slow
def test_e2e_report_command_regenerates_and_rerun_does_nothing(synth_e2e, tmp_path):
    from click.testing import CliRunner

    from stages.report.cli import report_command

    project, root = synth_e2e.project, synth_e2e.root
    out = tmp_path / "report"
    result = CliRunner().invoke(report_command, ["--catalog", str(root / "catalog.yaml"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    doc = (out / RP.REPORT_FILE).read_text()
    assert 'id="table-droid_metrics"' in doc and (out / "fig_accuracy_vs_iou.png").exists()
    assert doc == project.reader("report").open(RP.REPORT_FILE).read().decode()  # the stage's page
    again = project.run(until="report", scheduler="sync")
    assert again.ok and not again.executed


@pytest.mark.slow
def test_e2e_ablate_trains_and_evaluates_variants_into_one_table(synth_e2e, tmp_path):
    """Two ablation variants on the e2e store: perception caches are reused, only train,
    score and evaluate run per variant, and one table comes out.  `single_shot` starts from
    row 8's saved model, so `droid` runs first and gets its own row."""
    import json

    import pyarrow.parquet as pq
    import torch
    from safetensors.torch import load_file

    from pipeline.api import Project
    from schemas import train as TR
    from stages.report.ablations import merge_train_params
    from stages.report.cli import run_ablations

    project, root = synth_e2e.project, synth_e2e.root
    graphs_before = {c: r.fingerprint for c, r in project.readers("graphs").items()}
    catalog = synth_e2e.catalog_copy()
    # a short schedule: this checks the plumbing, not what the variants learn (two graph variants:
    # their per-frame scoring path is the cheap one; a few steps draw few frames to compute)
    catalog["stages"]["train"]["params"].update(stage1_iters=1, stage2_iters=2, max_val_windows=16,
                                                single_shot_windows=2, single_shot_iters=3)
    # and only the one-frame-per-event sets are scored (conftest.E2E_LATER_SEED_SCORE): the dense
    # set and the strided windows are ten times the interventions and no other table; their
    # windows alone are predicted (not every Test1 window: a third of this test's time), so
    # Table 2 has rows over those windows
    catalog["stages"]["score"]["params"].update(windows="test2", frame_stride=0, predict_all=False)
    before_last = {}

    def echo(line: str) -> None:  # what a run stopped before its last ablation would leave
        if line.startswith("[ablate] no_augmentation"):
            before_last["rows"] = list(pq.read_table(tmp_path / f"{EV.ABLATION_TABLE}.parquet")
                                           .to_pandas()[EV.COL_ABLATION])
            before_last["text"] = (tmp_path / "paper_tables.md").read_text()

    table = run_ablations(catalog, str(root), ["single_shot", "no_augmentation"], str(tmp_path), echo=echo)
    assert before_last["rows"] == ["droid", "single_shot"]
    assert "8. GCN + TRN Head + Data" in before_last["text"] and "7. GCN + TRN Head" not in before_last["text"]
    assert list(table[EV.COL_ABLATION]) == ["droid", "single_shot", "no_augmentation"]
    assert list(table[EV.COL_VARIANT]) == ["droid", "droid", "gcn_trn"]
    assert (table[EV.COL_WINDOWS] > 0).all()
    causation = table[f"{SC.METHOD_CAUSATION}/{EV.SCENARIO_ALL}/{EV.COL_MACC}"]
    assert causation.notna().all() and causation[0] == causation[1]   # single_shot's model is row 8's plus the head
    written = pq.read_table(tmp_path / f"{EV.ABLATION_TABLE}.parquet").to_pandas()
    assert len(written) == 3 and (written[EV.COL_TRAIN_SECONDS] > 0).all()
    # single_shot ran stage 3 only, on droid's saved model, whose every weight it keeps
    def checkpoint(row: int) -> str:
        overrides = json.loads(written[EV.COL_TRAIN_OVERRIDES][row])
        run = Project.from_dict(merge_train_params(catalog, overrides), base_dir=str(root))
        return run.reader("train").local_path(TR.CHECKPOINT_FILE)

    overrides = json.loads(written[EV.COL_TRAIN_OVERRIDES][1])
    assert overrides["stage1_iters"] == 0 and overrides["stage2_iters"] == 0
    assert overrides["init_checkpoint"] == checkpoint(0)
    base, distilled = load_file(checkpoint(0)), load_file(checkpoint(1))
    assert set(distilled) - set(base) and all(k.startswith("risk_head.") for k in set(distilled) - set(base))
    for name in base:
        assert torch.equal(base[name], distilled[name]), name
    text = (tmp_path / "paper_tables.md").read_text()
    assert "8. GCN + TRN Head + Data" in text and "7. GCN + TRN Head" in text     # Table 2 rows of the runs
    assert "Single-shot Risk Head" in text                                        # Table 4: the head's read-out
    assert {c: r.fingerprint for c, r in project.readers("graphs").items()} == graphs_before


def test_an_optional_method_gets_table_4_rows_only_where_the_risk_table_has_it(tables):
    """A variant's attention read-out (here pixel_attention: rows copied from causation, rank by
    rank) is evaluated like the core methods; without it there are no rows for it."""
    risk, windows, preds = tables
    d, _ = _droid(tables)
    assert SC.METHOD_PIXEL_ATTENTION not in d.index.get_level_values(0)
    extra = risk[risk[SC.COL_METHOD] == SC.METHOD_CAUSATION].assign(**{SC.COL_METHOD: SC.METHOD_PIXEL_ATTENTION})
    d2, out = _droid((pd.concat([risk, extra], ignore_index=True), windows, preds))
    row = d2.loc[(SC.METHOD_PIXEL_ATTENTION, "all")]
    assert row[EV.COL_WINDOWS] == 4 and row[EV.COL_ACC_50] == pytest.approx(0.25)   # = causation's
    paired = out[EV.PAIRED_TABLE]
    assert (paired[EV.COL_BASELINE] == SC.METHOD_PIXEL_ATTENTION).any()


def test_response_intervals_resample_sessions():
    """Session a: both windows right; session b: both wrong.  A replicate draws two sessions, so
    micro accuracy is 1 (a, a), 0.5 or 0 (b, b): the 95% interval is [0, 1]; one session: no interval."""
    windows = pd.DataFrame([window_row(c, f, "none", (np.nan,) * 4, response=r, test2=False, session=c)
                            for c, f, r in (("a", 10, 1), ("a", 20, 0), ("b", 10, 1), ("b", 20, 0))])
    preds = pd.DataFrame(prediction_rows([("a", 10, 0.2), ("a", 20, 0.9), ("b", 10, 0.8), ("b", 20, 0.3)]))
    preds[SC.COL_SESSION] = ["a", "a", "b", "b"]
    preds[SC.COL_RESPONSE] = [1, 0, 1, 0]
    out = response_table(preds, windows, "droid", EvaluateParams(response_bootstrap=200))
    model = out.set_index([EV.COL_SPLIT, EV.COL_METHOD, EV.COL_LABEL_OFFSET]).loc[
        (EV.SPLIT_TEST, EV.RESPONSE_METHOD_MODEL, 0)]
    assert model[EV.COL_SESSIONS] == 2 and model[EV.COL_MICRO_ACCURACY] == 0.5
    assert model[EV.COL_MICRO_ACCURACY + EV.LO] == 0.0 and model[EV.COL_MICRO_ACCURACY + EV.HI] == 1.0
    one = response_table(preds[preds[SC.COL_SESSION] == "a"], windows, "droid")
    row = one[(one[EV.COL_SPLIT] == EV.SPLIT_TEST) & (one[EV.COL_METHOD] == EV.RESPONSE_METHOD_MODEL)].iloc[0]
    assert row[EV.COL_SESSIONS] == 1 and np.isnan(row[EV.COL_MICRO_ACCURACY + EV.LO])
