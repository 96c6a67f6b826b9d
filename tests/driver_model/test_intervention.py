"""remove_tracklet / intervention_batch: exactly one node per frame, exactly its pixels."""
from __future__ import annotations

import pytest
import torch

from schemas.graphs import EMPTY_TRACK_ID
from stages.driver_model.intervention import intervention_batch, remove_tracklet, window_track_ids


def touched_pixels(box, h, w):
    """(H, W) bool: pixels [i, i+1) x [j, j+1) that overlap the box with positive area."""
    x1, y1, x2, y2 = box.tolist()
    xs, ys = torch.arange(w, dtype=torch.float64), torch.arange(h, dtype=torch.float64)
    cols = (xs + 1 > x1) & (xs < x2)
    rows = (ys + 1 > y1) & (ys < y2)
    return rows[:, None] & cols[None, :]


def test_remove_tracklet_exact_nodes_and_pixels(make_batch):
    batch = make_batch(b=2, t=6, k=5, size=64, n_tracks=3, seed=1)
    before = {f: getattr(batch, f).clone() for f in ("frames", "mask", "node_valid", "node_track_id")}
    k = 11
    out = remove_tracklet(batch, torch.tensor([k, -1]))
    for f, v in before.items():                                      # input untouched
        assert torch.equal(getattr(batch, f), v), f
    # row 1: no intervention at all
    assert torch.equal(out.frames[1], batch.frames[1]) and torch.equal(out.mask[1], batch.mask[1])
    assert torch.equal(out.node_valid[1], batch.node_valid[1])
    frames_hit = 0
    for t in range(6):
        hit = batch.node_track_id[0, t] == k
        assert hit.sum() <= 1
        # exactly the hit node is dropped, nothing else changes
        assert torch.equal(out.node_valid[0, t], batch.node_valid[0, t] & ~hit)
        assert torch.equal(out.node_track_id[0, t][~hit], batch.node_track_id[0, t][~hit])
        assert torch.all(out.node_track_id[0, t][hit] == EMPTY_TRACK_ID)
        region = torch.zeros(64, 64, dtype=torch.bool)
        if hit.any():
            frames_hit += 1
            region = touched_pixels(batch.node_box[0, t][hit][0], 64, 64)
            assert region.any()
        assert torch.equal(out.mask[0, t] == 0, region)              # mask starts all ones
        assert torch.all(out.frames[0, t][region] == 0)
        assert torch.equal(out.frames[0, t][~region], batch.frames[0, t][~region])
    assert frames_hit >= 2                                           # the tracklet spans frames
    # boxes, adjacency and stuff are not touched
    assert torch.equal(out.node_box, batch.node_box) and torch.equal(out.thing_adj, batch.thing_adj)


def test_box_rasterisation_clamps_and_rounds_outward(make_batch):
    batch = make_batch(b=1, t=1, k=2, size=32, n_tracks=0)
    batch.node_box[0, 0, 1] = torch.tensor([-5.0, 10.2, 7.5, 40.0])   # off the left and bottom
    batch.node_valid[0, 0, 1] = True
    batch.node_track_id[0, 0, 1] = 3
    out = remove_tracklet(batch, torch.tensor([3]))
    want = torch.ones(32, 32)
    want[10:32, 0:8] = 0                                             # floor(10.2)=10, ceil(7.5)=8
    assert torch.equal(out.mask[0, 0], want)
    # an absent id is a no-op
    same = remove_tracklet(batch, torch.tensor([99]))
    assert torch.equal(same.mask, batch.mask) and torch.equal(same.node_valid, batch.node_valid)


def test_intervention_batch_rows_in_sorted_track_order(make_batch):
    window = make_batch(b=1, t=5, k=6, size=48, n_tracks=4, seed=2)
    # shuffle ids so slot order is not id order
    remap = {10: 42, 11: 7, 12: 19, 13: 3}
    for old, new in remap.items():
        window.node_track_id[window.node_track_id == old] = new
    rows, ids = intervention_batch(window)
    present = sorted({int(v) for v in window.node_track_id[window.node_valid] if v >= 0})
    assert ids.tolist() == [-1] + present and present == sorted(present)
    assert rows.batch_size == 1 + len(present)
    assert torch.equal(window_track_ids(window), torch.tensor(present))
    assert torch.equal(rows.frames[0], window.frames[0]) and torch.equal(rows.mask[0], window.mask[0])
    for i, k in enumerate(present, start=1):
        single = remove_tracklet(window, torch.tensor([k]))
        assert torch.equal(rows.mask[i], single.mask[0]) and torch.equal(rows.frames[i], single.frames[0])
        assert torch.equal(rows.node_valid[i], single.node_valid[0])
        assert not (rows.node_track_id[i] == k).any()
        # every other tracklet is still there
        others = set(present) - {k}
        assert others <= {int(v) for v in rows.node_track_id[i][rows.node_valid[i]]}


def test_remove_object_also_where_it_is_not_a_node_and_only_valid_nodes(make_batch):
    """An object outside the top-K in some frames loses its pixels there too; a stale id in an
    invalid slot is neither dropped nor cut out."""
    window = make_batch(b=1, t=3, k=3, size=40, n_tracks=0)
    window.node_box[0, :, 1] = torch.tensor([2.0, 2.0, 10.0, 10.0])
    window.node_valid[0, 0, 1] = True                  # object 5 is a node in frame 0 only
    window.node_track_id[0, 0, 1] = 5
    window.node_track_id[0, 1, 2] = 5                  # frame 1: id left in an invalid slot
    window.node_box[0, 1, 2] = torch.tensor([30.0, 30.0, 38.0, 38.0])
    object_id = torch.full((1, 3, 2), -1, dtype=torch.int64)
    object_box = torch.zeros(1, 3, 2, 4)
    object_id[0, 0, 0], object_box[0, 0, 0] = 5, torch.tensor([2.0, 2.0, 10.0, 10.0])
    object_id[0, 2, 1], object_box[0, 2, 1] = 5, torch.tensor([20.0, 4.0, 26.5, 9.0])   # tracked, not a node
    object_id[0, 2, 0], object_box[0, 2, 0] = 6, torch.tensor([0.0, 20.0, 8.0, 30.0])    # another object
    from dataclasses import replace
    window = replace(window, node_object_id=window.node_track_id.clone(), object_id=object_id, object_box=object_box)
    out = remove_tracklet(window, torch.tensor([5]))
    want = torch.ones(3, 40, 40)
    want[0, 2:10, 2:10] = 0
    want[2, 4:9, 20:27] = 0                            # ceil(26.5) = 27
    assert torch.equal(out.mask[0], want)
    assert not out.node_valid[0, 0, 1] and out.node_track_id[0, 0, 1] == EMPTY_TRACK_ID
    assert out.node_track_id[0, 1, 2] == 5             # the invalid slot is not touched
    assert window_track_ids(window).tolist() == [5]    # only valid nodes make the window's objects


def test_cat_pads_object_slots_between_clips(make_batch):
    from dataclasses import replace
    a = make_batch(b=1, t=2, k=2, size=16, n_tracks=1, seed=3)
    b = make_batch(b=1, t=2, k=2, size=16, n_tracks=1, seed=4)
    a = replace(a, node_object_id=a.node_track_id.clone(), object_id=torch.full((1, 2, 1), 7),
                object_box=torch.ones(1, 2, 1, 4))
    b = replace(b, node_object_id=b.node_track_id.clone(), object_id=torch.full((1, 2, 3), 8),
                object_box=torch.full((1, 2, 3, 4), 2.0))
    both = type(a).cat([a, b])
    assert both.object_id.shape == (2, 2, 3) and both.object_box.shape == (2, 2, 3, 4)
    assert both.object_id[0].tolist() == [[7, -1, -1], [7, -1, -1]] and (both.object_box[0, :, 1:] == 0).all()
    assert torch.equal(both.select([1]).object_id, b.object_id)


def test_remove_several_objects_per_row_at_once_equals_one_after_another(make_batch):
    batch = make_batch(b=2, t=5, k=6, size=48, n_tracks=4, seed=3)
    present = sorted({int(v) for v in batch.node_track_id[batch.node_valid] if v >= 0})
    assert len(present) >= 3
    a, b, c = present[:3]
    both = remove_tracklet(batch, torch.tensor([[a, b], [c, -1]]))
    stepwise = remove_tracklet(remove_tracklet(batch, torch.tensor([a, c])), torch.tensor([b, -1]))
    for field in ("frames", "mask", "node_valid", "node_track_id"):
        assert torch.equal(getattr(both, field), getattr(stepwise, field)), field
    assert not ((both.node_track_id[0] == a) | (both.node_track_id[0] == b)).any()
    assert torch.equal(both.node_valid[1] & (both.node_track_id[1] == a), batch.node_valid[1] & (batch.node_track_id[1] == a))
    with pytest.raises(ValueError, match="expected \\(2,\\) or \\(2, J\\)"):
        remove_tracklet(batch, torch.tensor([a, b, c]))
