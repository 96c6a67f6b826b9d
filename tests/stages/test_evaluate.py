"""Evaluate-stage table functions on hand-made score/label tables."""
import numpy as np
import pandas as pd
import pytest

from schemas import evaluation as EV
from schemas import labels as LB
from schemas import scores as SC
from stages.evaluate import agreement_table, compute_tables, confusion_table, droid_picks, response_table


def _window(clip, end_frame, cause, box, test2=True, response=1):
    return {LB.COL_SESSION: "s", LB.COL_CLIP_ID: clip, LB.COL_WINDOW_END_IDX: end_frame // 10,
            LB.COL_WINDOW_END_FRAME: end_frame, LB.COL_TIMESTAMP_MS: end_frame * 33, LB.COL_INTENTION: 1,
            LB.COL_RESPONSE: response, LB.COL_CAUSE: cause, LB.COL_SPLIT: "test1", LB.COL_TEST2: test2,
            **dict(zip(LB.RISK_BOX, box)), LB.COL_RISK_TRACK_ID: -1}


def _risk_rows(clip, end_frame, tracks, go_removed, attention, go_baseline=0.2):
    """tracks: {track_id: box}; causation ranks by go_removed, correlation by attention, random by track order."""
    rows = []
    tids = list(tracks)
    for method, scores in ((SC.METHOD_CAUSATION, go_removed), (SC.METHOD_CORRELATION, attention),
                           (SC.METHOD_RANDOM, list(range(len(tids), 0, -1)))):
        order = np.argsort(-np.asarray(scores, float), kind="stable")
        rank = np.empty(len(tids), int)
        rank[order] = np.arange(1, len(tids) + 1)
        for k, tid in enumerate(tids):
            rows.append({SC.COL_CLIP_ID: clip, SC.COL_WINDOW_END_FRAME: end_frame, SC.COL_TRACK_ID: tid,
                         **dict(zip(SC.BOX, tracks[tid])), SC.COL_GO_BASELINE: go_baseline,
                         SC.COL_GO_REMOVED: go_removed[k], SC.COL_RISK_SCORE: float(scores[k]),
                         SC.COL_RANK: int(rank[k]), SC.COL_METHOD: method, SC.COL_TEST2: True,
                         SC.COL_WINDOW_END_IDX: end_frame // 10})
    return rows


@pytest.fixture
def tables():
    gt_a = (0, 0, 100, 100)
    windows = pd.DataFrame([
        _window("c1", 200, "crossing pedestrian", gt_a),
        _window("c1", 300, "congestion", (200, 0, 300, 100)),
        _window("c1", 400, "parked vehicle", (0, 0, 50, 50)),      # no tracklet scored -> miss
        _window("c1", 500, "sign", gt_a),                          # not one of the four scenarios
        _window("c1", 600, "congestion", (np.nan,) * 4),           # no GT box
    ])
    tracks = {1: (0, 0, 100, 100), 2: (200, 0, 300, 100), 3: (0, 0, 60, 100)}
    risk = pd.DataFrame(
        # window 200: causation picks 1 (GT, IoU 1), correlation picks 3 (IoU 0.6)
        _risk_rows("c1", 200, tracks, [0.9, 0.1, 0.3], [0.1, 0.2, 0.7])
        # window 300: causation picks 1 (wrong), correlation picks 2 (right)
        + _risk_rows("c1", 300, tracks, [0.8, 0.5, 0.1], [0.1, 0.9, 0.0]))
    return risk, windows


def test_droid_picks_count_missing_windows_as_misses(tables):
    risk, windows = tables
    picks = droid_picks(risk, windows)
    assert len(picks) == 3 * len(SC.METHODS)  # only the three evaluable Test2 windows
    cau = picks[picks[EV.COL_METHOD] == SC.METHOD_CAUSATION].set_index(LB.COL_WINDOW_END_FRAME)
    assert cau.loc[200, "iou"] == pytest.approx(1.0)
    assert cau.loc[300, "iou"] == 0.0
    assert cau.loc[400, "iou"] == 0.0 and not cau.loc[400, "picked"]


def test_droid_table_per_scenario(tables):
    risk, windows = tables
    out = compute_tables(risk, pd.DataFrame(columns=list(SC.PREDICTIONS_COLUMNS)), windows, None, "droid")
    droid = out[EV.DROID_TABLE].set_index([EV.COL_METHOD, EV.COL_SCENARIO])
    assert droid.loc[(SC.METHOD_CAUSATION, "crossing pedestrian"), EV.COL_MACC] == 1.0
    assert droid.loc[(SC.METHOD_CAUSATION, "congestion"), EV.COL_ACC_50] == 0.0
    # correlation: window 200 IoU 0.6 (correct at 0.5, 0.55 only), window 300 IoU 1
    assert droid.loc[(SC.METHOD_CORRELATION, "crossing pedestrian"), EV.COL_MACC] == pytest.approx(0.2)
    assert droid.loc[(SC.METHOD_CORRELATION, "congestion"), EV.COL_ACC_75] == 1.0
    assert droid.loc[(SC.METHOD_CAUSATION, EV.SCENARIO_ALL), EV.COL_WINDOWS] == 3
    assert droid.loc[(SC.METHOD_CAUSATION, EV.SCENARIO_ALL), EV.COL_ACC_50] == pytest.approx(1 / 3)
    assert np.isnan(droid.loc[(SC.METHOD_RANDOM, "crossing vehicle"), EV.COL_MACC])
    curves = out[EV.DROID_CURVE_TABLE]
    assert len(curves) == len(SC.METHODS) * 5 * 10


def test_agreement_against_counterfactual(tables):
    risk, windows = tables
    cf = pd.DataFrame({
        LB.COL_CLIP_ID: "c1", LB.COL_WINDOW_END_FRAME: [200, 200, 300, 300],
        LB.COL_INSTANCE_ID: [10, 11, 10, 12], LB.COL_CLASS: "person",
        "x1": [0, 200, 0, 200], "y1": 0, "x2": [100, 300, 100, 300], "y2": 100,
        LB.COL_CAUSAL: [True, True, False, True]})
    out = agreement_table(risk, windows, cf, "droid").set_index([EV.COL_METHOD, EV.COL_PREDICTED_SET])
    cau = out.loc[(SC.METHOD_CAUSATION, EV.PREDICTED_SET_TOP_K)]
    assert cau[EV.COL_WINDOWS] == 2 and cau[EV.COL_MULTI_CAUSAL] == 1
    assert cau[EV.COL_TOP1] == 0.5  # right on 200, wrong on 300
    # top-k sets: window 200 k=2 -> {1, 3}: tp 1; window 300 k=1 -> {1}: tp 0
    assert cau[EV.COL_PRECISION] == pytest.approx(1 / 3) and cau[EV.COL_RECALL] == pytest.approx(1 / 3)
    flip = out.loc[(SC.METHOD_CAUSATION, EV.PREDICTED_SET_GO_FLIP)]
    # go > 0.5: window 200 {1}, window 300 {1} -> tp 1 of 2 predicted, 1 of 3 causal
    assert flip[EV.COL_PRECISION] == 0.5 and flip[EV.COL_RECALL] == pytest.approx(1 / 3)
    assert out.loc[(SC.METHOD_CORRELATION, EV.PREDICTED_SET_TOP_K)][EV.COL_TOP1] == 0.5


def test_response_and_confusion_tables():
    preds = pd.DataFrame({
        SC.COL_SPLIT: ["test1"] * 4 + ["train"], SC.COL_RESPONSE: [0, 0, 1, 1, 1],
        SC.COL_P_GO: [0.9, 0.4, 0.3, 0.8, 0.1], SC.COL_P_STOP: [0.1, 0.6, 0.7, 0.2, 0.9],
        SC.COL_INTENTION: [0, 1, 1, -1, 0],
        SC.COL_INTENTION_PROB: [[0.9, 0.1], [0.2, 0.8], [0.6, 0.4], [0.5, 0.5], [1.0, 0.0]]})
    t = response_table(preds, "droid").iloc[0]
    assert t[EV.COL_WINDOWS] == 4
    assert t[EV.COL_MICRO_ACCURACY] == 0.5 and t[EV.COL_MACRO_ACCURACY] == 0.5
    nll = -np.mean(np.log([0.9, 0.4, 0.7, 0.2]))
    assert t[EV.COL_PERPLEXITY] == pytest.approx(nll)
    c = confusion_table(preds)
    resp = c[c[EV.COL_TASK] == EV.TASK_RESPONSE].set_index([EV.COL_TRUE, EV.COL_PRED])[EV.COL_COUNT]
    assert resp.loc[(0, 0)] == 1 and resp.loc[(0, 1)] == 1 and resp.loc[(1, 0)] == 1 and resp.loc[(1, 1)] == 1
    assert c[c[EV.COL_TASK] == EV.TASK_INTENTION][EV.COL_COUNT].sum() == 3


# ---------------------------------------------------------------- end to end on SynthHDD ----
# The shared `synth_e2e` run (tests/stages/conftest.py): synth -> perception (sim backends)
# -> graphs -> train (tiny) -> score -> evaluate; then `pipeline report` on the same store.


@pytest.mark.slow
def test_e2e_causation_beats_random_on_test2(synth_e2e):
    project = synth_e2e.project
    droid = project.reader("evaluate").table(EV.DROID_TABLE).to_pandas()
    overall = droid[droid[EV.COL_SCENARIO] == EV.SCENARIO_ALL].set_index(EV.COL_METHOD)
    assert overall.loc[SC.METHOD_CAUSATION, EV.COL_WINDOWS] > 0
    assert overall.loc[SC.METHOD_CAUSATION, EV.COL_MACC] > overall.loc[SC.METHOD_RANDOM, EV.COL_MACC], overall
    response = project.reader("evaluate").table(EV.RESPONSE_TABLE).to_pandas().iloc[0]
    assert response[EV.COL_WINDOWS] > 0 and np.isfinite(response[EV.COL_PERPLEXITY])
    agreement = project.reader("evaluate").table(EV.AGREEMENT_TABLE).to_pandas()
    assert len(agreement) == len(SC.METHODS) + 1 and (agreement[EV.COL_WINDOWS] > 0).all()


@pytest.mark.slow
def test_e2e_report_has_every_table_and_figure(synth_e2e):
    from stages.report import html as H

    project = synth_e2e.project
    evaluation = project.reader("evaluate")
    doc = evaluation.open(EV.REPORT_FILE).read().decode()
    for name in H.REPORT_TABLES:
        assert f'id="table-{name}"' in doc
    for name in (H.FIG_ACCURACY_CURVES, H.FIG_RESPONSE_PR, H.FIG_CONFUSION_RESPONSE, H.FIG_CONFUSION_INTENTION,
                 f"{H.FIG_RISK_PREFIX}0", f"{H.FIG_PICKS_PREFIX}0"):
        assert f'id="fig-{name}"' in doc
        assert evaluation.exists(f"{EV.FIGURE_PREFIX}{name}.png")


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
    doc = (out / EV.REPORT_FILE).read_text()
    assert 'id="table-droid_metrics"' in doc and (out / "fig_accuracy_vs_iou.png").exists()
    again = project.run(until="evaluate", scheduler="sync")
    assert again.ok and not again.executed


@pytest.mark.slow
def test_e2e_ablate_trains_and_evaluates_variants_into_one_table(synth_e2e, tmp_path):
    """Two ablation variants on the e2e store: perception caches are reused, only train,
    score and evaluate run per variant, and one table comes out."""
    import pyarrow.parquet as pq

    from stages.report.cli import run_ablations

    project, root = synth_e2e.project, synth_e2e.root
    graphs_before = {c: r.fingerprint for c, r in project.readers("graphs").items()}
    catalog = synth_e2e.catalog_copy()
    # a short schedule: this checks the plumbing, not what the variants learn
    catalog["stages"]["train"]["params"].update(stage1_iters=5, stage2_iters=15, max_val_windows=32)
    table = run_ablations(catalog, str(root), ["i3d_lstm", "no_augmentation"], str(tmp_path),
                          echo=lambda *_: None)
    assert list(table[EV.COL_ABLATION]) == ["i3d_lstm", "no_augmentation"]
    assert list(table[EV.COL_VARIANT]) == ["i3d_lstm", "droid"]
    assert (table[EV.COL_WINDOWS] > 0).all()
    assert table[f"{SC.METHOD_CAUSATION}/{EV.SCENARIO_ALL}/{EV.COL_MACC}"].notna().all()
    written = pq.read_table(tmp_path / f"{EV.ABLATION_TABLE}.parquet").to_pandas()
    assert len(written) == 2
    assert {c: r.fingerprint for c, r in project.readers("graphs").items()} == graphs_before
