"""Category-aware intervention (`train.params.removal_sampling`, stages/training/augment.py):
which object Algorithm 1 removes, and which object a placebo hole copies."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.catalog import CatalogError, build_params
from schemas import labels as LB
from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID
from schemas.labelspace import THING_INDEX
from stages.driver_model.batch import WindowBatch
from stages.train import TrainParams, _check_params
from stages.training.augment import RemovalSampling, choose_placebo_holes
from stages.training.loop import choose_interventions

T, N, SIZE = 4, 6, 160
CAR, PERSON, TRUCK = THING_INDEX["car"], THING_INDEX["person"], THING_INDEX["truck"]
# per row: objects 10-12 are cars (wide boxes), 13 a person (a narrow one), 14 a truck
ROW_OBJECTS = ((10, CAR, 30, 14), (11, CAR, 26, 12), (12, CAR, 34, 16), (13, PERSON, 6, 18), (14, TRUCK, 40, 24))


def batch_of(responses, objects=ROW_OBJECTS):
    """Rows with the same objects, side by side in a row of the image, still over the window."""
    B = len(responses)
    node_box = np.zeros((B, T, N, 4), np.float32)
    node_tid = np.full((B, T, N), EMPTY_TRACK_ID, np.int64)
    node_class = np.full((B, T, N), -1, np.int64)
    node_valid = np.zeros((B, T, N), bool)
    node_tid[:, :, 0], node_valid[:, :, 0], node_box[:, :, 0] = EGO_TRACK_ID, True, (0, 0, SIZE, SIZE)
    x = 2.0
    for j, (k, cls, w, h) in enumerate(objects):
        node_tid[:, :, j + 1], node_class[:, :, j + 1], node_valid[:, :, j + 1] = k, cls, True
        node_box[:, :, j + 1] = (x, 20, x + w, 20 + h)
        x += w + 2
    return WindowBatch(
        frames=torch.full((B, T, SIZE, SIZE, 3), 128, dtype=torch.uint8), mask=torch.ones(B, T, SIZE, SIZE),
        node_box=torch.from_numpy(node_box), node_valid=torch.from_numpy(node_valid),
        node_track_id=torch.from_numpy(node_tid), thing_adj=torch.zeros(B, T, N, N),
        stuff_mask=torch.zeros(B, T, 8, 28, 28), stuff_adj=torch.zeros(B, T, 8),
        intention=torch.zeros(B, dtype=torch.int64), response=torch.tensor(responses, dtype=torch.int64),
        node_class=torch.from_numpy(node_class))


def removed_shares(param, rows=4000, seed=0) -> dict[int, float]:
    chosen = choose_interventions(batch_of([LB.RESPONSE_GO] * rows), np.random.default_rng(seed), 1.0,
                                  RemovalSampling.from_param(param)).numpy()
    return {k: float(np.mean(chosen == k)) for k in (-1, 10, 11, 12, 13, 14)}


def test_uniform_removes_every_object_alike():
    shares = removed_shares("uniform")
    assert shares[-1] == 0
    for k in (10, 11, 12, 13, 14):
        assert shares[k] == pytest.approx(1 / 5, abs=0.025)


def test_balanced_gives_each_kind_present_the_same_chance():
    shares = removed_shares("balanced")
    # two kinds: persons (object 13 alone) and vehicles (cars 10-12 and truck 14, a quarter each)
    assert shares[13] == pytest.approx(1 / 2, abs=0.025)
    for k in (10, 11, 12, 14):
        assert shares[k] == pytest.approx(1 / 8, abs=0.02)


def test_class_weights_draw_in_proportion_and_zero_never_removes():
    shares = removed_shares({"person": 4.0, "truck": 0.0})   # cars weigh 1 each: 3 + 4 = 7
    assert shares[14] == 0
    assert shares[13] == pytest.approx(4 / 7, abs=0.025)
    for k in (10, 11, 12):
        assert shares[k] == pytest.approx(1 / 7, abs=0.02)
    only = removed_shares({"car": 0, "truck": 0})
    assert only[13] == 1.0


def test_a_row_whose_weights_are_all_zero_is_not_augmented():
    nothing = {name: 0 for name in THING_INDEX}
    chosen = choose_interventions(batch_of([LB.RESPONSE_GO] * 8), np.random.default_rng(0), 1.0,
                                  RemovalSampling.from_param(nothing))
    assert (chosen.numpy() == -1).all()


def test_stop_rows_are_never_removed_from_whatever_the_sampling():
    batch = batch_of([LB.RESPONSE_STOP] * 8 + [LB.RESPONSE_GO] * 8)
    chosen = choose_interventions(batch, np.random.default_rng(1), 1.0, RemovalSampling.from_param("balanced"))
    assert (chosen[:8] == -1).all() and (chosen[8:] >= 10).all()


def test_placebo_holes_copy_the_object_the_sampling_draws():
    # with cars and trucks at weight 0 every placebo hole has the person's box size (6 x 18)
    batch = batch_of([LB.RESPONSE_STOP] * 20 + [LB.RESPONSE_GO] * 20)
    holes, made = choose_placebo_holes(batch, np.random.default_rng(0), stop_prob=1.0, any_prob=1.0,
                                       sampling=RemovalSampling.from_param({"car": 0, "truck": 0}))
    holes = holes.numpy()
    has = np.isfinite(holes).all(-1).all(-1)
    assert made == int(has.sum()) >= 30
    wh = holes[has][:, :, 2:] - holes[has][:, :, :2]
    assert np.allclose(wh, (6, 18), atol=1e-4)
    # uniform: the copies take every object's size, the cars' 30 x 14 among them
    holes, _ = choose_placebo_holes(batch, np.random.default_rng(0), stop_prob=1.0, any_prob=1.0)
    widths = (holes[..., 2] - holes[..., 0]).numpy().reshape(-1)
    widths = set(np.round(widths[np.isfinite(widths)]).astype(int).tolist())
    assert {6, 30, 40} <= widths


def test_a_class_aware_draw_without_node_classes_is_a_clear_error():
    batch = replace(batch_of([LB.RESPONSE_GO] * 2), node_class=None)
    with pytest.raises(ValueError, match="node_class"):
        choose_interventions(batch, np.random.default_rng(0), 1.0, RemovalSampling.from_param("balanced"))


@pytest.mark.parametrize("value, problem", [
    ("by_size", "expected one of"),
    ({"lorry": 1.0}, r"unknown classes \['lorry'\]"),
    ({"person": -1}, "'person' must be a finite number >= 0"),
    ({"person": "many"}, "'person' must be a finite number >= 0"),
])
def test_a_bad_removal_sampling_param_names_what_is_wrong(value, problem):
    with pytest.raises(ValueError, match=problem):
        _check_params(TrainParams(removal_sampling=value))


def test_the_catalog_accepts_the_three_forms():
    for value in ("uniform", "balanced", {"person": 3.0, "car": 1}):
        params = build_params(TrainParams, {"removal_sampling": value}, "catalog.yaml", "stages.train.params")
        _check_params(params)
    with pytest.raises((CatalogError, ValueError), match="removal_sampling"):
        _check_params(build_params(TrainParams, {"removal_sampling": 3}, "catalog.yaml", "stages.train.params"))
