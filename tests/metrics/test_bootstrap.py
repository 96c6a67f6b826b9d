"""Event bootstrap: whole events are drawn, paired differences share the draws."""
import numpy as np

from stages.metrics import bootstrap as BS


def test_each_replicate_draws_every_event_count_once_in_total():
    rs = BS.resampling(np.array(["a", "a", "b", "c", "c", "c"]), replicates=50, seed=1)
    assert rs.weights.shape == (50, 3) and (rs.weights.sum(axis=1) == 3).all()
    assert rs.row_group.tolist() == [0, 0, 1, 2, 2, 2]


def test_frames_of_one_event_move_together():
    # event a: frames 1, 1; event b: frame 0.  Replicate means can only be 0, 2/3 (a + b) or 1
    rs = BS.resampling(np.array(["a", "a", "b"]), replicates=200, seed=0)
    means = BS.replicate_means(np.array([1.0, 1.0, 0.0]), rs)[:, 0]
    assert set(np.round(means, 6)) <= {0.0, round(2 / 3, 6), 1.0}
    assert len(set(np.round(means, 6))) == 3


def test_interval_brackets_the_mean_and_is_seeded():
    rng = np.random.default_rng(0)
    values = rng.random(40)
    groups = np.repeat(np.arange(20), 2)
    lo, hi = BS.mean_interval(values, BS.resampling(groups, 500, seed=3))
    assert lo[0] < values.mean() < hi[0]
    lo2, hi2 = BS.mean_interval(values, BS.resampling(groups, 500, seed=3))
    assert (lo, hi) == (lo2, hi2)


def test_one_event_has_no_interval_and_identical_methods_differ_by_zero():
    lo, hi = BS.mean_interval(np.array([1.0, 0.0]), BS.resampling(np.array([7, 7]), 100))
    assert np.isnan(lo[0]) and np.isnan(hi[0])
    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    d, lo, hi = BS.paired_difference_interval(a, a.copy(), BS.resampling(np.array([0, 1, 2]), 100))
    assert d.tolist() == [0, 0] and lo.tolist() == [0, 0] and hi.tolist() == [0, 0]
    # a constant shift of +1 on every frame: the difference is exactly 1 in every replicate
    d, lo, hi = BS.paired_difference_interval(a + 1, a, BS.resampling(np.array([0, 1, 2]), 100))
    assert d.tolist() == [1, 1] and lo.tolist() == [1, 1] and hi.tolist() == [1, 1]
