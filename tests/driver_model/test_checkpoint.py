"""Checkpoint round trip: same config, same extra, identical outputs; clear errors."""
from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from stages.driver_model import (CheckpointError, ModelConfig, build_model, load_checkpoint,
                                 save_checkpoint)


@pytest.mark.parametrize("variant", ["droid", "gcn_multihead"])
def test_round_trip_identical_outputs(tmp_path, make_batch, variant):
    torch.manual_seed(0)
    cfg = ModelConfig.tiny(variant=variant, use_spatial=False)
    model = build_model(cfg)
    batch = make_batch(b=2)
    model.train()
    model(batch)                                   # move BatchNorm running stats off init
    model.eval()
    with torch.no_grad():
        want = model(batch)
    path = save_checkpoint(tmp_path / "ckpt" / "model.safetensors", model, cfg,
                           {"step": 7, "stage": 2, "loss": 0.25})
    loaded, cfg2, extra = load_checkpoint(path)
    assert cfg2 == cfg and extra == {"step": 7, "stage": 2, "loss": 0.25}
    loaded.eval()
    with torch.no_grad():
        got = loaded(batch)
    assert torch.equal(got.response_logits, want.response_logits)
    assert torch.equal(got.intention_logits, want.intention_logits)
    assert torch.equal(got.ego_attention, want.ego_attention)
    with safe_open(str(path), framework="pt") as f:         # plain safetensors + JSON metadata
        meta = f.metadata()
        assert json.loads(meta["config"])["variant"] == variant
        assert "backbone.Mixed_3c.b0.bn.running_mean" in f.keys()


def test_config_dict_round_trip_and_named():
    for cfg in (ModelConfig.paper(), ModelConfig.tiny(variant="gcn", use_stuff=False)):
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert ModelConfig.named("tiny", d_model=32).d_model == 32
    assert ModelConfig.named("paper") == ModelConfig()
    with pytest.raises(ValueError, match="unknown model config"):
        ModelConfig.named("huge")
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        ModelConfig.from_dict({"d_modle": 3})


def test_bad_files_and_extra(tmp_path):
    cfg = ModelConfig.tiny()
    model = build_model(cfg)
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "a.safetensors", model, cfg, {"x": object()})
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match=str(junk)):
        load_checkpoint(junk)
