"""The attention baselines and I3D + LSTM (paper Table 2 rows 1-4): what each reads and reads out."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from stages.driver_model import ModelConfig, build_model
from stages.driver_model.attention import ObjectAttentionHead, PixelAttentionHead, box_mass


def test_box_mass_hand_computed():
    # a 2x2 grid over a 4 px image: cells of 2 px, masses 0.1 0.2 / 0.3 0.4
    alpha = torch.tensor([[[0.1, 0.2], [0.3, 0.4]]])
    boxes = torch.tensor([[[0.0, 0.0, 4.0, 4.0],      # everything
                           [0.0, 0.0, 2.0, 2.0],      # the top-left cell
                           [1.0, 0.0, 3.0, 2.0],      # half of each top cell: 0.05 + 0.1
                           [3.0, 3.0, 5.0, 5.0]]])    # a quarter of the bottom-right cell, rest outside
    got = box_mass(alpha, boxes, 4)
    assert torch.allclose(got, torch.tensor([[1.0, 0.1, 0.15, 0.1]]))


def test_pixel_attention_is_a_distribution_that_avoids_holes():
    torch.manual_seed(0)
    head = PixelAttentionHead(d=6, hidden=8, layers=2, dropout=0.0)
    grid = torch.randn(2, 6, 3, 4, 4)
    mask = torch.ones(2, 1, 3, 4, 4)
    mask[0, 0, 1, :2, :2] = 0                              # a hole at step 1 of window 0
    mask[1, 0, 2] = 0                                      # window 1, step 2: all hole
    logits, alpha = head(grid * mask, mask)                # holes are 0 in the model's grid
    assert logits.shape == (2, 2) and alpha.shape == (2, 3, 4, 4)
    assert torch.allclose(alpha.sum(dim=(2, 3)), torch.ones(2, 3))
    assert (alpha[0, 1, :2, :2] == 0).all()
    assert torch.allclose(alpha[1, 2], torch.full((4, 4), 1 / 16))   # nothing to see: uniform
    assert len(head.cells) == 2


def test_object_attention_weights_valid_things_only_and_no_nan_without_objects():
    torch.manual_seed(1)
    head = ObjectAttentionHead(d=5, hidden=8, layers=2, dropout=0.0)
    nodes = torch.randn(1, 2, 4, 5, requires_grad=True)
    valid = torch.tensor([[[True, True, False, True], [True, False, False, False]]])
    logits, weights = head(nodes, valid)
    assert weights[0, 0, 0] == 0 and weights[0, 0, 2] == 0          # ego and invalid slot
    assert weights[0, 0].sum().item() == pytest.approx(1.0)
    assert (weights[0, 1] == 0).all()                                # a frame without objects
    logits.sum().backward()
    assert torch.isfinite(nodes.grad).all()
    assert head.lstm.num_layers == 2


def test_i3d_lstm_reads_mixed_5c_with_a_two_layer_lstm_and_ignores_the_graphs(make_batch):
    torch.manual_seed(2)
    cfg = ModelConfig.tiny(variant="i3d_lstm", input_size=32, top_k=4)
    model = build_model(cfg).eval()
    assert model.head.lstm.num_layers == 2 and model.head.lstm.input_size == model.backbone.channels_5c
    batch = make_batch(b=1, t=20, k=4, size=32, n_tracks=3)
    moved = replace(batch, node_box=batch.node_box.flip(2), thing_adj=1 - batch.thing_adj)
    with torch.no_grad():
        assert torch.equal(model(batch).response_logits, model(moved).response_logits)
    assert not cfg.joint_intention and ModelConfig.tiny(variant="i3d_lstm_multihead").joint_intention


@pytest.mark.parametrize("variant", ["pixel_attention", "object_attention"])
def test_attention_variants_read_out_per_node_and_train(make_batch, variant):
    torch.manual_seed(3)
    cfg = ModelConfig.tiny(variant=variant, input_size=32, top_k=4)
    model = build_model(cfg)
    batch = make_batch(b=2, t=20, k=4, size=32, n_tracks=3)
    out = model(batch)
    assert out.readout.shape == (2, 20, 5) and out.future_logits is None
    assert (out.readout[:, :, 0] == 0).all() and (out.readout[~batch.node_valid] == 0).all()
    assert cfg.readout_method == variant and not cfg.joint_intention
    out.response_logits.sum().backward()
    assert all(p.grad is not None for p in model.head.parameters())
