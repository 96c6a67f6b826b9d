"""Ablation catalog overrides (the runs themselves are exercised in tests/stages/test_evaluate.py)."""
import click
import pytest

from stages.driver_model.config import ModelConfig
from stages.report.cli import ABLATIONS, COMMANDS, merge_train_params, run_ablations
from stages.train import TrainParams, model_config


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
        assert not cfg.use_spatial and cfg.variant == "droid"


def test_unknown_ablation_is_a_clear_error(tmp_path):
    with pytest.raises(click.BadParameter, match="unknown ablation"):
        run_ablations({}, str(tmp_path), ["gcn", "nope"], str(tmp_path / "out"))
