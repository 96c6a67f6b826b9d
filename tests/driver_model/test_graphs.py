"""Node features (RoIAlign + max, MaskAlign), the relation softmax and the GCNs."""
from __future__ import annotations

import math

import torch

from stages.driver_model.graphs import (EgoStuffGraph, EgoThingGraph, Relation, ResidualGCN,
                                        mask_align, roi_max_features)


def test_roi_max_reads_inside_the_box_only():
    fmap = torch.zeros(2, 3, 28, 28)
    fmap[0, :, 4:11, 4:11] = torch.tensor([1.0, 2.0, 3.0])[:, None, None]   # object at px 32..88
    fmap[1, 1, 20:24, 20:24] = 7.0                  # exactly one ego roi bin (bins average)
    boxes = torch.tensor([[[0, 0, 224, 224], [32, 32, 80, 80], [150, 150, 200, 200]],
                          [[0, 0, 224, 224], [150, 150, 180, 180], [0, 0, 50, 50]]], dtype=torch.float32)
    out = roi_max_features(fmap, boxes, (224, 224), roi_size=7)
    assert out.shape == (2, 3, 3)
    assert torch.allclose(out[0, 0], torch.tensor([1.0, 2.0, 3.0]))       # ego = whole frame
    assert torch.allclose(out[0, 1], torch.tensor([1.0, 2.0, 3.0]))
    assert torch.equal(out[0, 2], torch.zeros(3))
    assert out[1, 0, 1] == 7.0 and out[1, 1, 1] > 5 and out[1, 2].abs().sum() == 0


def test_mask_align_is_masked_mean():
    torch.manual_seed(0)
    fmap = torch.randn(2, 4, 28, 28)
    masks = (torch.rand(2, 3, 28, 28) < 0.3).float()
    masks[1, 2] = 0
    feats, present = mask_align(fmap, masks)
    for m in range(2):
        for s in range(2):
            sel = masks[m, s].bool()
            assert torch.allclose(feats[m, s], fmap[m][:, sel].mean(dim=1), atol=1e-5)
    assert present.tolist() == [[True, True, True], [True, True, False]]
    assert torch.equal(feats[1, 2], torch.zeros(4))
    # a 28x28 mask on a 14x14 map: area-weighted mean over 2x2 cells
    small = torch.randn(1, 4, 14, 14)
    mk = torch.zeros(1, 1, 28, 28)
    mk[0, 0, 0:2, 0:4] = 1                        # covers cells (0,0) and (0,1) fully
    f, p = mask_align(small, mk)
    assert p.item() and torch.allclose(f[0, 0], small[0, :, 0, 0:2].mean(dim=1), atol=1e-6)


def test_relation_matches_formula_and_rows_are_distributions():
    torch.manual_seed(1)
    rel = Relation(8)
    x = torch.randn(3, 5, 8)
    edges = torch.rand(3, 5, 5) < 0.5
    g = rel(x, edges)
    fs = (edges | torch.eye(5, dtype=torch.bool)).double()
    fa = (rel.w(x).double() @ rel.w_prime(x).double().transpose(1, 2)) / math.sqrt(8)
    want = fs * fa.exp() / (fs * fa.exp()).sum(-1, keepdim=True)
    assert torch.allclose(g.double(), want, atol=1e-6)
    assert torch.allclose(g.sum(-1), torch.ones(3, 5))
    assert torch.all(g[~(edges | torch.eye(5, dtype=torch.bool))] == 0)
    # a node with no edges keeps its self-loop
    g0 = rel(x, torch.zeros(3, 5, 5, dtype=torch.bool))
    assert torch.allclose(g0, torch.eye(5).expand(3, 5, 5))


def test_residual_gcn_layers():
    torch.manual_seed(2)
    gcn = ResidualGCN(6, 2)
    x = torch.randn(2, 4, 6)
    g = torch.softmax(torch.randn(2, 4, 4), -1)
    h1 = torch.relu(gcn.norms[0](g @ gcn.weights[0](x) + x))
    want = g @ gcn.weights[1](h1) + h1                           # no norm after the last layer
    assert torch.allclose(gcn(x, g), want, atol=1e-6)


def thing_inputs(seed=0, m=2, n=6, d=8):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(m, n, d, generator=g)
    valid = torch.ones(m, n, dtype=torch.bool)
    valid[:, -2:] = False
    adj = (torch.rand(m, n, n, generator=g) < 0.6).float()
    return x, valid, adj


def test_ego_thing_ignores_invalid_nodes_and_uses_spatial():
    torch.manual_seed(3)
    graph = EgoThingGraph(8, 2, use_spatial=True)
    x, valid, adj = thing_inputs()
    ego, g = graph(x, valid, adj)
    assert ego.shape == (2, 8) and g.shape == (2, 6, 6)
    x2 = x.clone()
    x2[:, -2:] = 100 * torch.randn(2, 2, 8)                     # invalid nodes change
    ego2, g2 = graph(x2, valid, adj)
    assert torch.allclose(ego, ego2) and torch.allclose(g, g2)
    assert torch.all(g[:, :, -2:][:, :4] == 0)                  # no weight on invalid nodes
    # spatial indicator: a valid node cut from the ego by adj gets weight 0
    adj2 = adj.clone()
    adj2[:, 0, 1] = adj2[:, 1, 0] = 0
    _, g3 = graph(x, valid, adj2)
    assert torch.all(g3[:, 0, 1] == 0)
    adj2[:, 0, 1] = adj2[:, 1, 0] = 1
    _, g4 = graph(x, valid, adj2)
    assert torch.all(g4[:, 0, 1] > 0)
    # without the spatial relation the adjacency is ignored
    graph.use_spatial = False
    _, ga = graph(x, valid, adj)
    _, gb = graph(x, valid, torch.zeros_like(adj))
    assert torch.allclose(ga, gb) and torch.all(ga[:, 0, :4] > 0)


def test_ego_stuff_only_ego_edges():
    torch.manual_seed(4)
    graph = EgoStuffGraph(8, 1)
    ego = torch.randn(2, 8)
    stuff = torch.randn(2, 4, 8)
    edge = torch.tensor([[True, False, True, False], [False, False, False, False]])
    out = graph(ego, stuff, edge)
    stuff2 = stuff.clone()
    stuff2[:, [1, 3]] += 10                                     # not connected to the ego
    assert torch.allclose(out, graph(ego, stuff2, edge))
    stuff2[0, 0] += 10                                          # connected
    assert not torch.allclose(out[0], graph(ego, stuff2, edge)[0])
    # no edges: the ego only has its self-loop -> x W + x
    assert torch.allclose(out[1], graph.gcn.weights[0](ego[1]) + ego[1], atol=1e-6)
