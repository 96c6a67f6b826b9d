"""Ablation catalog overrides (the runs themselves are exercised in tests/stages/test_evaluate.py)."""
import click
import pytest

from stages.driver_model.config import ModelConfig
from stages.report.cli import ABLATIONS, COMMANDS, merge_train_params, run_ablations
from stages.train import TrainParams, _check_params, model_config


def test_commands_are_report_and_ablate():
    assert [c.name for c in COMMANDS] == ["report", "ablate"]


def test_merge_keeps_catalog_params_and_deep_merges_model_overrides():
    raw = {"store": "./cache", "stages": {"train": {"device": "cpu", "params": {
        "config": "tiny", "stage1_iters": 5, "model_overrides": {"top_k": 4}}}}}
    merged = merge_train_params(raw, ABLATIONS["ego_thing_only"])
    params = merged["stages"]["train"]["params"]
    assert params["stage1_iters"] == 5 and params["variant"] == "gcn_trn"
    assert params["model_overrides"] == {"top_k": 4, "use_stuff": False}
    assert merged["stages"]["train"]["device"] == "cpu"
    assert raw["stages"]["train"]["params"]["model_overrides"] == {"top_k": 4}  # input untouched
    assert merge_train_params({}, {"augment": False})["stages"]["train"]["params"] == {"augment": False}


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_ablation_builds_a_valid_model_config(name):
    params = merge_train_params({}, ABLATIONS[name])["stages"]["train"]["params"]
    cfg = model_config(TrainParams(**params))
    assert isinstance(cfg, ModelConfig)
    if name == "ego_stuff_only":
        assert not cfg.graph_thing and cfg.graph_stuff
    if name == "no_spatial":
        assert not cfg.use_spatial and cfg.variant == "gcn_trn"
    # Table 3's reference row is Table 2 row 7: only the full model (and, beyond the paper, its
    # category-aware and single-shot twins) trains with augmentation
    masking = ("counterfactual_masking", "counterfactual_masking_decoys")
    if name in ("placebo", *masking, "counterfactual_rendered"):   # beyond the paper
        assert params["augment"] == ("counterfactual" if name in masking else "placebo")
    else:
        assert params["augment"] is (name in ("droid", "category_balanced", "single_shot"))
    assert params.get("counterfactual_windows", False) is (name == "counterfactual_rendered")
    assert params.get("counterfactual_decoys", False) is (name == "counterfactual_masking_decoys")
    _check_params(TrainParams(**params))
    assert params.get("removal_sampling", "uniform") == ("balanced" if name == "category_balanced" else "uniform")
    # the single-shot head rides on row 8 alone
    assert cfg.single_shot is (name == "single_shot")
    if name == "single_shot":
        assert cfg.variant == "droid" and cfg.readout_method == "single_shot"


def test_unknown_ablation_is_a_clear_error(tmp_path):
    with pytest.raises(click.BadParameter, match="unknown ablation"):
        run_ablations({}, str(tmp_path), ["gcn", "nope"], str(tmp_path / "out"))
    with pytest.raises(click.BadParameter, match="no ablations to run"):
        run_ablations({}, str(tmp_path), [], str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_synthhdd_only_ablations_need_a_synth_source_and_set_its_rendered_frames(tmp_path):
    from stages.report.ablations import SYNTH_ONLY, default_ablations, merge_source_params

    hdd = {"sources": {"hdd": {"kind": "hdd", "root": "/data/hdd"}}}
    synth = {"sources": {"a": {"kind": "synth", "sessions": 4}, "b": {"kind": "hdd", "root": "/x"}}}
    assert not set(SYNTH_ONLY) & set(default_ablations(hdd)) and default_ablations(synth) == list(ABLATIONS)
    with pytest.raises(click.BadParameter, match="counterfactual_masking.*no synth source"):
        run_ablations(hdd, str(tmp_path), ["gcn", "counterfactual_masking"], str(tmp_path / "out"))
    merged = merge_source_params(synth, {"counterfactual_train_frames": 60})
    assert merged["sources"]["a"] == {"kind": "synth", "sessions": 4, "counterfactual_train_frames": 60}
    assert merged["sources"]["b"] == synth["sources"]["b"] and "counterfactual_train_frames" not in synth["sources"]["a"]


def _result(name, variant, macc_by_method, perplexity=0.5):
    """An AblationResult with Table 4 rows: method -> {scenario: (macc, lo, hi, n)}."""
    import numpy as np
    import pandas as pd

    from schemas import evaluation as EV
    from stages.report.ablations import AblationResult
    rows = []
    for method, cells in macc_by_method.items():
        for scenario, (m, lo, hi, n) in cells.items():
            rows.append({EV.COL_METHOD: method, EV.COL_SCENARIO: scenario, EV.COL_WINDOWS: n,
                         EV.COL_ACC_50: m + 0.1, EV.COL_ACC_50 + EV.LO: np.nan, EV.COL_ACC_50 + EV.HI: np.nan,
                         EV.COL_ACC_75: m, EV.COL_ACC_75 + EV.LO: lo, EV.COL_ACC_75 + EV.HI: hi,
                         EV.COL_MACC: m, EV.COL_MACC + EV.LO: lo, EV.COL_MACC + EV.HI: hi})
    response = {EV.COL_WINDOWS: 100, EV.COL_SESSIONS: 4, EV.COL_PERPLEXITY: perplexity,
                EV.COL_PERPLEXITY + EV.LO: perplexity - 0.1, EV.COL_PERPLEXITY + EV.HI: perplexity + 0.1,
                EV.COL_INTENTION_MAP: 0.3}
    return AblationResult(name, variant, response, pd.DataFrame(rows), 10.0, 20.0)


def test_paper_tables_rows_cells_and_slashes():
    from stages.report.ablations import paper_tables, tables_text
    all_ = "all"
    results = {
        "i3d_lstm": _result("i3d_lstm", "i3d_lstm", {"causation": {all_: (0.2, 0.1, 0.3, 50)}}, 0.9),
        "gcn_trn": _result("gcn_trn", "gcn_trn", {"causation": {all_: (0.3, 0.2, 0.4, 50)}}, 0.7),
        "droid": _result("droid", "droid", {"causation": {all_: (0.4, 0.3, 0.5, 50), "congestion": (0.5, 0.4, 0.6, 9)},
                                            "correlation": {all_: (0.35, 0.25, 0.45, 50)},
                                            "random": {all_: (0.1, 0.05, 0.15, 50), "congestion": (0.2, 0.1, 0.3, 0)}},
                         0.4),
        "pixel_attention": _result("pixel_attention", "pixel_attention",
                                   {"pixel_attention": {all_: (0.25, 0.2, 0.3, 50)}}),
    }
    t = paper_tables(results)
    assert list(t[2]["model"]) == ["1. I3D + LSTM", "3. Pixel-level Attention", "7. GCN + TRN Head",
                                   "8. GCN + TRN Head + Data Augmentation"]
    assert list(t[2]["intention mAP"]) == ["/", "/", "0.300", "0.300"]      # heads with intention: TRN only here
    assert t[2]["perplexity"].iloc[0] == "0.900 [0.800, 1.000]"
    # Table 3: gcn_trn is the reference of three groups; droid the augmentation row
    assert list(t[3]["model"]) == ["TRN Head", "Ego-Thing Graph + Ego-Stuff Graph", "Appearance + Spatial Relation",
                                   "Without Augmentation", "With Augmentation"]
    t4 = t[4].set_index("model")
    assert list(t4.index) == ["Random Selection", "Pixel-level Attention", "GCN + TRN Head",
                              "GCN + TRN Head + Data Augmentation"]
    assert t4.loc["GCN + TRN Head + Data Augmentation", "all mAcc"] == "0.400 [0.300, 0.500]"
    assert t4.loc["GCN + TRN Head + Data Augmentation", "congestion mAcc"] == "0.500 [0.400, 0.600]"
    assert t4.loc["Random Selection", "run"] == "droid" and t4.loc["Random Selection", "congestion mAcc"] == "—"
    assert t4.loc["GCN + TRN Head", "crossing pedestrian mAcc"] == "—"       # no row for that scenario
    t5 = t[5]
    assert list(zip(t5["model"], t5["augmentation"], t5["causal inference"])) == [
        ("I3D + LSTM", "no", "yes"), ("GCN + TRN Head", "no", "yes"), ("GCN + TRN Head", "yes", "no"),
        ("GCN + TRN Head", "yes", "yes")]
    assert t5["congestion mAcc"].iloc[3] == "0.500 [0.400, 0.600]" and t5["congestion Acc0.5"].iloc[3] == "0.600"
    text = tables_text(t)
    assert "Table 5" in text and "Pixel-level Attention" in text


def test_the_ablation_table_has_no_intention_map_for_a_variant_without_an_intention_head():
    import math

    from schemas import evaluation as EV
    from stages.report.ablations import ABLATIONS, ablation_row
    for name, has_head in (("object_attention", False), ("gcn", False), ("i3d_lstm_multihead", True),
                           ("gcn_trn", True)):
        row = ablation_row(_result(name, ABLATIONS[name]["variant"], {}), ABLATIONS[name])
        assert (row[EV.COL_INTENTION_MAP] == 0.3) if has_head else math.isnan(row[EV.COL_INTENTION_MAP]), name


def test_tables_are_rewritten_after_each_ablation_leaving_no_temporary_file(tmp_path):
    """run_ablations writes after every ablation: the second write replaces the first's files,
    leaving no temporary file beside them."""
    import pyarrow.parquet as pq

    from schemas import evaluation as EV
    from stages.report.ablations import TABLE_FILES, TEXT_FILE, write_tables
    gcn = _result("gcn", "gcn", {"causation": {"all": (0.3, 0.2, 0.4, 50)}})
    droid = _result("droid", "droid", {"causation": {"all": (0.4, 0.3, 0.5, 50)}})
    tmp_path = tmp_path / "ablation"      # not there yet: the first write creates it
    write_tables([{EV.COL_ABLATION: "gcn"}], {"gcn": gcn}, str(tmp_path))
    assert "8. GCN + TRN Head + Data Augmentation" not in (tmp_path / TEXT_FILE).read_text()
    write_tables([{EV.COL_ABLATION: "gcn"}, {EV.COL_ABLATION: "droid"}], {"gcn": gcn, "droid": droid}, str(tmp_path))
    assert list(pq.read_table(tmp_path / f"{EV.ABLATION_TABLE}.parquet").to_pandas()[EV.COL_ABLATION]) == ["gcn", "droid"]
    assert "5. GCN" in (tmp_path / TEXT_FILE).read_text()
    assert "8. GCN + TRN Head + Data Augmentation" in (tmp_path / TEXT_FILE).read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"{EV.ABLATION_TABLE}.parquet", f"{EV.ABLATION_TABLE}.csv", TEXT_FILE, *TABLE_FILES.values()])


def test_an_alias_run_fills_the_rows_of_its_twin():
    from stages.report.ablations import paper_tables
    t = paper_tables({"no_augmentation": _result("no_augmentation", "gcn_trn", {}, 0.7)})
    assert list(t[2]["model"]) == ["7. GCN + TRN Head"]
    assert "Without Augmentation" in list(t[3]["model"]) and "TRN Head" in list(t[3]["model"])


def test_ablation_scoring_params_leave_the_catalog_untouched():
    from stages.report.ablations import ABLATION_SCORE_PARAMS
    raw = {"stages": {"score": {"device": "cpu", "params": {"windows": "test2_dense", "frame_stride": 9}}}}
    merged = merge_train_params(raw, ABLATION_SCORE_PARAMS, stage="score")
    assert merged["stages"]["score"] == {"device": "cpu", "params": {"windows": "test2", "frame_stride": 0,
                                                                     "placebo": False}}
    assert raw["stages"]["score"]["params"] == {"windows": "test2_dense", "frame_stride": 9}
