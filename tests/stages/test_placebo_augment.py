"""Placebo holes of `train.params.augment: placebo` and the category-aware removals of
`augment: category` (stages/training/augment.py)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from schemas import hdd_layout as HL
from schemas import labels as LB
from schemas.labelspace import THING_INDEX
from schemas.graphs import EGO_TRACK_ID, EMPTY_TRACK_ID
from stages.driver_model.batch import WindowBatch
from stages.driver_model.intervention import remove_boxes
from stages.training.augment import (apply_category_interventions, augment_mode, choose_category_interventions,
                                     choose_placebo_holes, decoy_holes)
from stages.training.loop import choose_interventions

T, N, M, SIZE = 6, 4, 4, 112


def batch_of(responses, seed=0):
    """Rows with 3 objects each (ids 10, 11, 12; object 12 beyond the top-K nodes in frames 3-5),
    moving boxes of different sizes, object 11 absent in frame 0."""
    rng = np.random.default_rng(seed)
    B = len(responses)
    node_box = np.zeros((B, T, N, 4), np.float32)
    node_tid = np.full((B, T, N), EMPTY_TRACK_ID, np.int64)
    node_valid = np.zeros((B, T, N), bool)
    object_id = np.full((B, T, M), -1, np.int64)
    object_box = np.zeros((B, T, M, 4), np.float32)
    node_tid[:, :, 0], node_valid[:, :, 0] = EGO_TRACK_ID, True
    node_box[:, :, 0] = (0, 0, SIZE, SIZE)
    for b in range(B):
        sizes = rng.uniform(6, 24, (3, 2))
        x0 = rng.uniform(0, 40, 3)
        for j, k in enumerate((10, 11, 12)):
            for t in range(T):
                if k == 11 and t == 0:
                    continue
                x = x0[j] + 2 * t + 30 * j
                box = (x, 40 + 10 * j, x + sizes[j, 0], 40 + 10 * j + sizes[j, 1])
                object_id[b, t, j], object_box[b, t, j] = k, box
                if not (k == 12 and t >= 3):
                    node_tid[b, t, j + 1], node_valid[b, t, j + 1], node_box[b, t, j + 1] = k, True, box
    return WindowBatch(
        frames=torch.full((B, T, SIZE, SIZE, 3), 128, dtype=torch.uint8), mask=torch.ones(B, T, SIZE, SIZE),
        node_box=torch.from_numpy(node_box), node_valid=torch.from_numpy(node_valid),
        node_track_id=torch.from_numpy(node_tid), thing_adj=torch.zeros(B, T, N, N),
        stuff_mask=torch.zeros(B, T, 8, 28, 28), stuff_adj=torch.zeros(B, T, 8),
        intention=torch.zeros(B, dtype=torch.int64), response=torch.tensor(responses, dtype=torch.int64),
        node_object_id=torch.from_numpy(node_tid.copy()), object_id=torch.from_numpy(object_id),
        object_box=torch.from_numpy(object_box))


def _iou_area(a, b):
    ix = min(a[2], b[2]) - max(a[0], b[0])
    iy = min(a[3], b[3]) - max(a[1], b[1])
    return max(ix, 0) * max(iy, 0)


def test_stop_windows_get_holes_that_never_touch_an_object_and_copy_an_objects_size():
    stop, go = LB.RESPONSE_STOP, LB.RESPONSE_GO
    batch = batch_of([stop] * 12 + [go] * 12)
    holes, made = choose_placebo_holes(batch, np.random.default_rng(0), stop_prob=1.0, any_prob=0.0)
    holes = holes.numpy()
    has = np.isfinite(holes).all(-1).any(-1)  # (B,)
    assert has[:12].all() and not has[12:].any() and made == 12  # Stop only when any_prob = 0
    obj, obox = batch.object_id.numpy(), batch.object_box.numpy()
    for b in np.flatnonzero(has):
        present = np.isfinite(holes[b]).all(-1)
        templates = []
        for k in (10, 11, 12):
            frames_k = (obj[b] == k).any(-1)
            if not np.array_equal(frames_k, present):
                continue
            boxes_k = np.stack([obox[b, t][obj[b, t] == k][0] for t in np.flatnonzero(frames_k)])
            wh = boxes_k[:, 2:] - boxes_k[:, :2]
            if np.allclose(wh, holes[b, present, 2:] - holes[b, present, :2], atol=1e-4):
                templates.append(k)
        assert templates, f"row {b}: the hole is no object's size and duration"
        for t in np.flatnonzero(present):  # never over any tracked box, node or not
            for m in np.flatnonzero(obj[b, t] >= 0):
                assert _iou_area(holes[b, t], obox[b, t, m]) == 0.0, (b, t, m)
            assert holes[b, t, 0] >= 0 and holes[b, t, 2] <= SIZE and holes[b, t, 1] >= 0 and holes[b, t, 3] <= SIZE
    cut = remove_boxes(batch, torch.from_numpy(holes))
    assert (cut.mask[has].sum() < batch.mask[has].sum()) and torch.equal(cut.node_valid, batch.node_valid)


def test_any_window_gets_a_hole_with_placebo_prob_and_the_draw_is_reproducible():
    batch = batch_of([LB.RESPONSE_GO, LB.RESPONSE_STOP] * 100, seed=1)
    holes, made = choose_placebo_holes(batch, np.random.default_rng(3), stop_prob=0.0, any_prob=0.25)
    has = np.isfinite(holes.numpy()).all(-1).any(-1)
    assert 0.15 < has[0::2].mean() < 0.35 and 0.15 < has[1::2].mean() < 0.35, (has[0::2].mean(), has[1::2].mean())
    again, _ = choose_placebo_holes(batch, np.random.default_rng(3), stop_prob=0.0, any_prob=0.25)
    assert torch.equal(torch.nan_to_num(holes, -1.0), torch.nan_to_num(again, -1.0)) and made == has.sum()


def test_with_both_modes_eligible_windows_get_one_hole_whatever_their_label():
    batch = batch_of([LB.RESPONSE_GO, LB.RESPONSE_STOP] * 20, seed=2)
    removed = choose_interventions(batch, np.random.default_rng(0), 1.0)
    holes, _ = choose_placebo_holes(batch, np.random.default_rng(1), stop_prob=1.0, any_prob=0.0)
    placebo = np.isfinite(holes.numpy()).all(-1).any(-1)
    go = batch.response.numpy() == LB.RESPONSE_GO
    assert (removed.numpy()[go] >= 0).all() and (removed.numpy()[~go] < 0).all()
    assert placebo[~go].all() and not placebo[go].any()


@pytest.mark.parametrize("value,mode", [(True, "paper"), ("paper", "paper"), ("placebo", "placebo"),
                                        ("category", "category"), (False, None), ("none", None)])
def test_augment_modes(value, mode):
    assert augment_mode(value) == mode


def test_unknown_augment_mode_is_a_clear_error():
    with pytest.raises(ValueError, match="augment='sometimes'"):
        augment_mode("sometimes")


# objects of batch_of: 10 a car, 11 a bus (vehicles), 12 a person
CLASS_OF = {10: THING_INDEX["car"], 11: THING_INDEX["bus"], 12: THING_INDEX["person"]}


def category_batch(rows):
    """rows: (response, cause name) per row, on batch_of's three objects."""
    batch = batch_of([r for r, _ in rows], seed=4)
    node_class = torch.full(batch.node_valid.shape, -1, dtype=torch.int64)
    for k, c in CLASS_OF.items():
        node_class[batch.node_track_id == k] = c
    cause = torch.tensor([HL.CAUSE_CLASSES.index(c) if c else -1 for _, c in rows], dtype=torch.int64)
    future = torch.stack([torch.full((T, 3), int(r)) for r, _ in rows])
    return replace(batch, node_class=node_class, cause=cause, future_response=future)


def test_category_removals_take_a_whole_kind_and_flip_only_for_the_causes_kind():
    stop, go = LB.RESPONSE_STOP, LB.RESPONSE_GO
    rows = ([(stop, "congestion")] * 40 + [(stop, "crossing pedestrian")] * 40 + [(stop, "sign")] * 20
            + [(go, "none")] * 20 + [(stop, None)] * 10)
    batch = category_batch(rows)
    removals, response, decoy_of = choose_category_interventions(batch, np.random.default_rng(0), prob=1.0)
    assert decoy_of == [[]] * len(rows)                               # no decoys unless asked for
    for b, ((label, cause), removed, new) in enumerate(zip(rows, removals, response.tolist())):
        if label == go or cause is None:
            assert removed == [] and new == label, (b, removed)      # Go and unknown causes: untouched
        elif cause == "sign":                                         # no object is the cause: a whole
            assert sorted(removed) in ([10, 11], [12]) and new == stop, (b, removed)   # kind, stays Stop
        elif new == go:                                               # every object of the cause's kind
            assert sorted(removed) == ([10, 11] if cause == "congestion" else [12]), (b, removed)
        else:                                                         # every object of the other kind
            assert sorted(removed) == ([12] if cause == "congestion" else [10, 11]) and new == stop, (b, removed)
    flipped = (response[:80] == go).numpy()
    assert 0.3 < flipped[:40].mean() < 0.7 and 0.3 < flipped[40:80].mean() < 0.7   # both branches drawn
    sign_kinds = {tuple(sorted(r)) for r in removals[80:100]}
    assert sign_kinds == {(10, 11), (12,)}                            # either kind for a sign
    again, _, _ = choose_category_interventions(batch, np.random.default_rng(0), prob=1.0)
    assert again == removals


def test_category_prob_zero_leaves_the_batch_and_applying_removes_and_masks_future_labels():
    stop, go = LB.RESPONSE_STOP, LB.RESPONSE_GO
    batch = category_batch([(stop, "congestion"), (stop, "crossing pedestrian"), (stop, "sign")])
    removals, response, decoy_of = choose_category_interventions(batch, np.random.default_rng(0), prob=0.0,
                                                                 decoys=True)
    assert removals == [[], [], []] and decoy_of == [[], [], []] and torch.equal(response, batch.response)
    removals = [[10, 11], [10], []]
    response = torch.tensor([go, stop, stop])
    out = apply_category_interventions(batch, removals, response)
    assert out.response.tolist() == [go, stop, stop]
    kept = out.node_valid & (out.node_object >= 0)
    assert set(out.node_object[0][kept[0]].tolist()) == {12}          # both vehicles' nodes dropped
    assert set(out.node_object[1][kept[1]].tolist()) == {11, 12}
    assert torch.equal(out.node_valid[2], batch.node_valid[2]) and torch.equal(out.frames[2], batch.frames[2])
    for t, m in (batch.object_id[0] == 11).nonzero().tolist():        # also beyond the nodes: pixels cut
        x1, y1, x2, y2 = batch.object_box[0, t, m].round().int().tolist()
        assert out.mask[0, t, y1 + 1:y2 - 1, x1 + 1:x2 - 1].sum() == 0
    assert (out.future_response[0] == -1).all() and torch.equal(out.future_response[1:], batch.future_response[1:])


def test_category_mode_needs_classes_and_causes():
    with pytest.raises(ValueError, match="node classes and cause labels"):
        choose_category_interventions(batch_of([LB.RESPONSE_STOP]), np.random.default_rng(0), 1.0)


def test_with_decoys_the_causes_kind_is_either_removed_for_go_or_kept_beside_decoys_for_stop():
    stop, go = LB.RESPONSE_STOP, LB.RESPONSE_GO
    rows = [(stop, "congestion")] * 40 + [(stop, "crossing pedestrian")] * 40 + [(stop, "sign")] * 10 + [(go, "none")] * 10
    batch = category_batch(rows)
    removals, response, decoy_of = choose_category_interventions(batch, np.random.default_rng(1), prob=1.0, decoys=True)
    vehicles, persons = [10, 11], [12]
    for b, ((label, cause), removed, new, decoyed) in enumerate(zip(rows, removals, response.tolist(), decoy_of)):
        causal, other = (vehicles, persons) if cause == "congestion" else (persons, vehicles)
        if label == go:
            assert (removed, decoyed, new) == ([], [], go), b
        elif cause == "sign":                                         # no object can be the cause: as before
            assert decoyed == [] and sorted(removed) in (vehicles, persons) and new == stop, b
        elif new == go:                                               # the cause's kind removed, no decoys
            assert sorted(removed) == causal and decoyed == [], b
        else:                                                         # kept, decoys of it, the other kind removed
            assert sorted(decoyed) == causal and sorted(removed) == other and new == stop, b
    kept = np.array([bool(d) for d in decoy_of[:80]])
    assert 0.3 < kept[:40].mean() < 0.7 and 0.3 < kept[40:].mean() < 0.7   # both branches for both causes


def test_decoys_copy_each_objects_boxes_to_clear_places_that_do_not_overlap_each_other():
    stop = LB.RESPONSE_STOP
    batch = category_batch([(stop, "congestion")] * 16)
    decoy_of = [[10, 11]] * 8 + [[]] * 8
    holes, made = decoy_holes(batch, decoy_of, np.random.default_rng(0))
    holes = holes.numpy()
    assert holes.shape == (16, T, 2, 4) and not np.isfinite(holes[8:]).any()
    obj, obox = batch.object_id.numpy(), batch.object_box.numpy()
    placed = np.isfinite(holes).all(-1).any(1)                         # (B, J) decoy cut
    assert made == placed.sum() >= 12                                   # most find a place in 112 px frames
    for b in range(8):
        for j, k in enumerate(decoy_of[b]):
            if not placed[b, j]:
                continue
            frames_k = (obj[b] == k).any(-1)
            assert np.array_equal(np.isfinite(holes[b, :, j]).all(-1), frames_k), (b, k)   # same frames
            for t in np.flatnonzero(frames_k):
                own = obox[b, t][obj[b, t] == k][0]
                assert np.allclose(holes[b, t, j, 2:] - holes[b, t, j, :2], own[2:] - own[:2], atol=1e-4)
                for m in np.flatnonzero(obj[b, t] >= 0):              # never over a tracked box
                    assert _iou_area(holes[b, t, j], obox[b, t, m]) == 0.0, (b, t, j, m)
        if placed[b].all():                                             # nor over the row's other decoy
            for t in np.flatnonzero(np.isfinite(holes[b, :, 0]).all(-1) & np.isfinite(holes[b, :, 1]).all(-1)):
                assert _iou_area(holes[b, t, 0], holes[b, t, 1]) == 0.0, (b, t)
    again, _ = decoy_holes(batch, decoy_of, np.random.default_rng(0))
    assert np.array_equal(np.nan_to_num(again.numpy(), nan=-1.0), np.nan_to_num(holes, nan=-1.0))
    cut = remove_boxes(batch, torch.from_numpy(holes))                  # several holes per frame at once
    for b, j in zip(*np.nonzero(placed)):
        t = int(np.flatnonzero(np.isfinite(holes[b, :, j]).all(-1))[0])
        x1, y1, x2, y2 = np.ceil(holes[b, t, j]).astype(int).tolist()
        assert cut.mask[b, t, y1:y2 - 1, x1:x2 - 1].sum() == 0
    assert torch.equal(cut.node_valid, batch.node_valid)
