"""DriverModel end to end: every variant on the tiny config, the paper config at B=1,
attention as a distribution, interventions seen by the model, parameter groups."""
from __future__ import annotations

import time

import pytest
import torch

from stages.driver_model import (VARIANTS, BatchShapeError, ModelConfig, ModelConfigError,
                                 build_model, remove_tracklet)


@pytest.mark.parametrize("variant", VARIANTS)
def test_tiny_variants_shapes(variant, make_batch):
    torch.manual_seed(0)
    cfg = ModelConfig.tiny(variant=variant)
    model = build_model(cfg).eval()
    batch = make_batch(b=2)
    with torch.no_grad():
        out = model(batch)
    assert out.response_logits.shape == (2, 2)
    assert out.intention_logits.shape == (2, 12)
    assert out.ego_attention.shape == (2, 20, 21)
    assert out.go_score.shape == (2,)
    assert torch.allclose(out.go_score, torch.softmax(out.response_logits, -1)[:, 0])
    assert torch.isfinite(out.response_logits).all()
    if variant in ("gcn_trn", "droid"):
        assert out.future_logits.shape == (2, cfg.frames, cfg.dec_steps, 2)
    if variant == "i3d_lstm":
        assert torch.equal(out.ego_attention, torch.zeros(2, 20, 21))


def test_ablation_flags(make_batch):
    batch = make_batch(b=1)
    thing_only = build_model(ModelConfig.tiny(variant="gcn_trn", use_stuff=False))
    stuff_only = build_model(ModelConfig.tiny(variant="gcn_trn", use_thing=False)).eval()
    assert thing_only.stuff_graph is None and thing_only.thing_graph is not None
    assert stuff_only.thing_graph is None and stuff_only.stuff_graph is not None
    with torch.no_grad():
        assert torch.equal(stuff_only(batch).ego_attention, torch.zeros(1, 20, 21))
    with pytest.raises(ModelConfigError, match="droid"):
        ModelConfig.tiny(variant="droid", use_stuff=False)
    with pytest.raises(ModelConfigError, match="variant"):
        ModelConfig.tiny(variant="transformer")


@pytest.mark.parametrize("use_spatial", [True, False])
def test_ego_attention_is_a_distribution_over_valid_nodes(use_spatial, make_batch):
    torch.manual_seed(1)
    model = build_model(ModelConfig.tiny(use_spatial=use_spatial)).eval()
    batch = make_batch(b=2, seed=3)
    with torch.no_grad():
        att = model(batch).ego_attention                              # (B, T, N)
    valid = batch.node_valid
    assert torch.all(att >= 0)
    assert torch.allclose(att.sum(-1), torch.ones(2, 20), atol=1e-5)
    assert torch.all(att[~valid] == 0)
    assert torch.all(att[..., 0] > 0)                                 # ego self-loop
    connected = valid & (batch.thing_adj[..., 0, :] > 0.5) if use_spatial else valid
    assert torch.all(att[connected] > 0)
    if use_spatial:                                                   # cut by f_s (self-loop aside)
        cut = valid & (batch.thing_adj[..., 0, :] < 0.5)
        cut[..., 0] = False
        assert cut.any() and torch.all(att[cut] == 0)


def test_removed_tracklet_leaves_the_graph(make_batch):
    torch.manual_seed(2)
    model = build_model(ModelConfig.tiny()).eval()
    batch = make_batch(b=1, seed=4)
    k = 12
    where = batch.node_track_id == k                                  # (1, T, N)
    assert where.any()
    with torch.no_grad():
        base = model(batch)
        cut = model(remove_tracklet(batch, torch.tensor([k])))
    linked = where & (batch.thing_adj[..., 0, :] > 0.5)
    assert linked.any() and torch.all(base.ego_attention[linked] > 0)
    assert torch.all(cut.ego_attention[where] == 0)
    assert not torch.allclose(base.response_logits, cut.response_logits)
    # the other nodes keep being attended to (still a distribution over what is left)
    assert torch.allclose(cut.ego_attention.sum(-1), torch.ones(1, 20), atol=1e-5)


def test_parameter_groups_and_stage1_forward(make_batch):
    model = build_model(ModelConfig.tiny()).eval()
    bb = {id(p) for p in model.backbone_parameters()}
    hd = {id(p) for p in model.head_parameters()}
    assert bb and hd and not (bb & hd) and bb | hd == {id(p) for p in model.parameters()}
    assert {id(p) for p in model.backbone.parameters()} <= bb
    batch = make_batch(b=2)
    with torch.no_grad():
        assert torch.allclose(model.forward_backbone_intention(batch), model(batch).intention_logits)


def test_all_parameters_train(make_batch):
    torch.manual_seed(3)
    model = build_model(ModelConfig.tiny(dropout=0.0)).train()
    out = model(make_batch(b=2))
    loss = (torch.nn.functional.cross_entropy(out.response_logits, torch.tensor([0, 1]))
            + torch.nn.functional.cross_entropy(out.intention_logits, torch.tensor([3, 5]))
            + out.future_logits.square().mean())
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not dead, dead


def test_resize_keeps_holes_and_scales_boxes(make_batch):
    model = build_model(ModelConfig.tiny(input_size=112))
    batch = make_batch(b=1, t=20)
    batch.mask[0, 3, 100, 101] = 0                                    # a one-pixel hole at 224
    x, m, scale = model._inputs(batch)
    assert x.shape == (1, 3, 20, 112, 112) and scale == 0.5
    assert m[0, 0, 3, 50, 50] == 0 and m.sum() == 20 * 112 * 112 - 1
    ref = batch.frames[0, 5, :2, :2].double().mean(dim=(0, 1)) / 127.5 - 1   # area average
    assert torch.allclose(x[0, :, 5, 0, 0].double(), ref, atol=1e-5)
    assert x.min() >= -1 and x.max() <= 1


def test_temporal_stride_two_keeps_one_graph_per_frame(make_batch):
    model = build_model(ModelConfig.tiny(temporal_stride_before_mixed3c=2)).eval()
    assert ModelConfig.tiny().temporal_stride_before_mixed3c == 2
    assert ModelConfig.paper().temporal_stride_before_mixed3c == 1
    batch = make_batch(b=1)
    with torch.no_grad():
        feats = model.backbone(*model._inputs(batch)[:2])
        att = model(batch).ego_attention
    assert feats["mixed_3c"].shape[2] == 10                           # 20 frames -> 10 steps
    assert att.shape == (1, 20, 21)                                   # still one graph per frame
    assert torch.all(att[~batch.node_valid] == 0)
    assert torch.allclose(att.sum(-1), torch.ones(1, 20), atol=1e-5)


def test_bad_batch_shapes_are_named(make_batch):
    model = build_model(ModelConfig.tiny())
    with pytest.raises(BatchShapeError, match="node_box"):
        model(make_batch(b=1, k=10))
    with pytest.raises(BatchShapeError, match="frames"):
        model(make_batch(b=1, t=12))


@pytest.mark.slow
def test_paper_config_forward_on_cpu(make_batch):
    """Every paper number at batch 1 (about 10 s on one busy CPU thread)."""
    cfg = ModelConfig.paper()
    assert (cfg.d_model, cfg.top_k, cfg.frames, cfg.input_size, cfg.width, cfg.trn_hidden,
            cfg.dec_steps, cfg.num_stuff) == (512, 20, 20, 224, 1.0, 1024, 3, 8)
    torch.manual_seed(4)
    model = build_model(cfg).eval()
    assert (model.backbone.channels_3c, model.backbone.channels_5c) == (480, 1024)
    batch = make_batch(b=1)
    t0 = time.perf_counter()
    with torch.no_grad():
        out = model(batch)
    elapsed = time.perf_counter() - t0
    assert out.response_logits.shape == (1, 2) and out.intention_logits.shape == (1, 12)
    assert out.ego_attention.shape == (1, 20, 21) and out.future_logits.shape == (1, 20, 3, 2)
    assert torch.allclose(out.ego_attention.sum(-1), torch.ones(1, 20), atol=1e-5)
    print(f"paper forward B=1: {elapsed:.2f} s")


def test_batchnorm_momentum_follows_config():
    """pytorch-i3d's 0.01 for the paper (pretrained stats); tiny trains from scratch for a
    few hundred steps and needs 0.1, or eval mode sees near-init running stats."""
    for cfg, want in ((ModelConfig.paper(), 0.01), (ModelConfig.tiny(), 0.1)):
        bns = [m for m in build_model(cfg).backbone.modules() if isinstance(m, torch.nn.BatchNorm3d)]
        assert len(bns) == 57 and all(m.momentum == want for m in bns)
