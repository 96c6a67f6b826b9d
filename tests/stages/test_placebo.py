"""Placebo boxes: same size, same frames, inside the image, on no object; seeded."""
import numpy as np
import pytest

from stages.scoring.placebo import placebo_boxes

W, H = 100, 60


def _scene():
    """Two objects over 4 frames; object A (slot 0) is absent in frame 2."""
    a = np.array([[10, 20, 30, 40]] * 4, np.float32)
    a[2] = np.nan
    b = np.array([[40, 20, 60, 40]] * 4, np.float32)
    others = np.stack([a, b], axis=1)                       # (T, M, 4)
    ok = np.isfinite(others).all(-1)
    return a, others, ok


def _inter(p, q):
    return max(0, min(p[2], q[2]) - max(p[0], q[0])) * max(0, min(p[3], q[3]) - max(p[1], q[1]))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_placebo_is_a_translated_copy_on_free_ground(seed):
    own, others, ok = _scene()
    pl = placebo_boxes(own, others, ok, W, H, np.random.default_rng(seed))
    assert pl.clear
    present = np.isfinite(own).all(1)
    assert (np.isfinite(pl.boxes).all(1) == present).all()          # the same frames
    shift = pl.boxes[present] - own[present]
    assert np.allclose(shift, shift[0]) and np.allclose(shift[:, 0], shift[:, 2])  # one translation
    assert shift[0, 1] == 0                                          # the same image rows come first
    w, h = pl.boxes[0, 2] - pl.boxes[0, 0], pl.boxes[0, 3] - pl.boxes[0, 1]
    assert (w, h) == (20, 20)
    for t in np.flatnonzero(present):
        box = pl.boxes[t]
        assert box[0] >= 0 and box[2] <= W and box[1] >= 0 and box[3] <= H
        for m in np.flatnonzero(ok[t]):
            assert _inter(box, others[t, m]) == 0


def test_placebo_is_deterministic_per_seed_and_varies_across_seeds():
    own, others, ok = _scene()
    a = placebo_boxes(own, others, ok, W, H, np.random.default_rng(5)).boxes
    b = placebo_boxes(own, others, ok, W, H, np.random.default_rng(5)).boxes
    np.testing.assert_array_equal(a, b)
    picks = {tuple(placebo_boxes(own, others, ok, W, H, np.random.default_rng(s)).boxes[0]) for s in range(10)}
    assert len(picks) > 1


def test_no_free_place_gives_the_least_overlap_and_says_so():
    own = np.array([[0, 0, 50, 60]], np.float32)   # half the frame
    others = np.array([[[0, 0, 50, 60], [50, 0, 100, 60]]], np.float32)  # the other half is an object too
    pl = placebo_boxes(own, others, np.ones((1, 2), bool), W, H, np.random.default_rng(0))
    assert not pl.clear
    assert placebo_boxes(np.full((2, 4), np.nan, np.float32), others.repeat(2, 0), np.ones((2, 2), bool), W, H,
                         np.random.default_rng(0)) is None
    too_big = np.array([[0, 0, 120, 60]], np.float32)
    assert placebo_boxes(too_big, others, np.ones((1, 2), bool), W, H, np.random.default_rng(0)) is None
