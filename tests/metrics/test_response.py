"""Response/intention metrics against scikit-learn on random data."""
import numpy as np
import pytest
from sklearn.metrics import accuracy_score, average_precision_score, log_loss, recall_score

from stages.metrics import response as M


def _random(n, c, seed, ties=False):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(n, c))
    if ties:  # coarse scores so that many rows tie
        logits = np.round(logits, 0)
    probs = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    labels = rng.integers(0, c, size=n)
    return probs, labels


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("ties", [False, True])
def test_average_precision_matches_sklearn(seed, ties):
    probs, labels = _random(200, 2, seed, ties)
    for c in (0, 1):
        ours = M.average_precision(probs[:, c], labels == c)
        assert ours == pytest.approx(average_precision_score(labels == c, probs[:, c]), abs=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_response_metrics_match_sklearn(seed):
    probs, labels = _random(300, 2, seed)
    out = M.response_metrics(probs, labels)
    assert out["perplexity"] == pytest.approx(log_loss(labels, probs, labels=[0, 1]), rel=1e-10)
    assert out["perplexity_exp"] == pytest.approx(np.exp(out["perplexity"]))
    pred = probs.argmax(1)
    assert out["micro_accuracy"] == pytest.approx(accuracy_score(labels, pred))
    assert out["macro_accuracy"] == pytest.approx(recall_score(labels, pred, average="macro"))
    ap = [average_precision_score(labels == c, probs[:, c]) for c in (0, 1)]
    assert out["response_map"] == pytest.approx(np.mean(ap), abs=1e-12)


def test_unlabelled_rows_are_dropped():
    probs, labels = _random(100, 2, 7)
    labels_with_holes = labels.copy()
    labels_with_holes[::3] = -1
    keep = labels_with_holes >= 0
    assert M.perplexity(probs, labels_with_holes) == pytest.approx(M.perplexity(probs[keep], labels[keep]))
    assert M.macro_accuracy(probs, labels_with_holes) == pytest.approx(M.macro_accuracy(probs[keep], labels[keep]))


def test_macro_accuracy_only_counts_present_classes():
    # class 2 is predicted but never true: it must not pull the mean down
    probs = np.array([[0.9, 0.05, 0.05], [0.1, 0.1, 0.8], [0.1, 0.8, 0.1]])
    labels = np.array([0, 0, 1])
    assert M.macro_accuracy(probs, labels) == pytest.approx((0.5 + 1.0) / 2)
    assert M.macro_accuracy(probs, labels) == pytest.approx(
        recall_score(labels, probs.argmax(1), labels=[0, 1], average="macro"))


@pytest.mark.parametrize("seed", range(3))
def test_intention_map_skips_absent_classes(seed):
    probs, _ = _random(400, 12, seed)
    rng = np.random.default_rng(seed + 100)
    labels = rng.choice([0, 1, 2, 3, 5, 8], size=400)  # classes 4, 6, 7, 9, 10, 11 absent
    out = M.intention_map(probs, labels)
    assert out.skipped == (4, 6, 7, 9, 10, 11)
    expected = [average_precision_score(labels == c, probs[:, c]) for c in (0, 1, 2, 3, 5, 8)]
    assert out.value == pytest.approx(np.mean(expected), abs=1e-12)
    no_bg = M.intention_map(probs, labels, include_background=False)
    assert 0 not in no_bg.per_class
    assert no_bg.value == pytest.approx(np.mean(expected[1:]), abs=1e-12)


def test_confident_miss_is_finite_and_bad_input_raises():
    probs = np.array([[1.0, 0.0]])
    assert np.isfinite(M.perplexity(probs, [1])) and M.perplexity(probs, [1]) > 20
    with pytest.raises(ValueError, match="out of range"):
        M.perplexity(probs, [2])
    with pytest.raises(ValueError, match="matching"):
        M.perplexity(probs, [0, 1])
    assert np.isnan(M.average_precision([0.2, 0.3], [False, False]))
