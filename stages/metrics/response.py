"""Driver response and intention metrics (paper section 6.2, docs/METRICS.md).

Definitions chosen here, where the paper leaves room:

- **perplexity** is reported the way the paper (and Xu et al. CVPR 2017, which
  it follows) reports it: the mean negative log-likelihood, natural log, of the
  predicted probability of the true class.  Their values (0.37 ... 0.69) are
  NLLs, not exp(NLL), which would be >= 1.  `perplexity_exp` (= exp of it) is
  offered for readers who expect the textbook definition.
- **macro accuracy** = mean over classes *present in the ground truth* of the
  per-class recall (scikit-learn `recall_score(average="macro")` restricted to
  the present labels); **micro accuracy** = fraction of correct argmax
  predictions (= `accuracy_score`).
- **average precision** is the step-wise area of scikit-learn's
  `average_precision_score`: sum over distinct score thresholds of
  (R_n - R_{n-1}) * P_n; tied scores form one threshold.  Written here rather
  than imported so that the metric is ours to test against the reference.
- **response mAP** = mean of AP(Go) and AP(Stop), each class scored by its own
  probability column (per-frame mAP, docs/METRICS.md).
- **intention mAP** = mean AP over the 12 intention classes, *background
  included* by default (docs/METRICS.md: "over the 12 classes");
  `include_background=False` drops class 0.  A class absent from the ground
  truth has undefined AP: it is skipped and listed in `skipped`.

Inputs: `probs (n, C)` float rows of class probabilities (or any scores for
AP), `labels (n,)` int class indices.  Rows whose label is negative
(unlabelled) are dropped by every function.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas import train as TR

EPS = 1e-12  # clamps p(true) before the log so a confident miss costs ~27.6 nats, not inf


def _clean(probs, labels) -> tuple[np.ndarray, np.ndarray]:
    probs = np.asarray(probs, dtype=np.float64)
    labels = np.asarray(labels).astype(np.int64).reshape(-1)
    if probs.ndim != 2 or probs.shape[0] != labels.shape[0]:
        raise ValueError(f"probs must be (n, C) matching labels (n,); got {probs.shape} and {labels.shape}")
    keep = labels >= 0
    if np.any(labels[keep] >= probs.shape[1]):
        raise ValueError(f"label {labels[keep].max()} out of range for {probs.shape[1]} classes")
    return probs[keep], labels[keep]


def perplexity(probs, labels) -> float:
    """Mean negative log-likelihood (nats) of the true class; see module doc."""
    probs, labels = _clean(probs, labels)
    if labels.size == 0:
        return float("nan")
    p_true = probs[np.arange(labels.size), labels]
    return float(np.mean(-np.log(np.clip(p_true, EPS, 1.0))))


def micro_accuracy(probs, labels) -> float:
    """Fraction of rows whose argmax equals the label."""
    probs, labels = _clean(probs, labels)
    if labels.size == 0:
        return float("nan")
    return float(np.mean(probs.argmax(axis=1) == labels))


def per_class_recall(probs, labels) -> dict[int, float]:
    """Recall of each class present in `labels` (class index -> recall)."""
    probs, labels = _clean(probs, labels)
    pred = probs.argmax(axis=1)
    return {int(c): float(np.mean(pred[labels == c] == c)) for c in np.unique(labels)}


def macro_accuracy(probs, labels) -> float:
    """Mean per-class recall over the classes present in the ground truth."""
    recalls = per_class_recall(probs, labels)
    return float(np.mean(list(recalls.values()))) if recalls else float("nan")


def average_precision(scores, positive) -> float:
    """AP of one class: `scores (n,)` higher = more positive, `positive (n,)` bool.

    NaN when there is no positive (AP undefined).
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    positive = np.asarray(positive, dtype=bool).reshape(-1)
    n_pos = int(positive.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-scores, kind="mergesort")
    scores, positive = scores[order], positive[order]
    tp = np.cumsum(positive)
    # last index of each run of tied scores = one threshold
    last = np.r_[np.flatnonzero(np.diff(scores) != 0), scores.size - 1]
    tp_at, n_at = tp[last], last + 1
    precision = tp_at / n_at
    recall = tp_at / n_pos
    recall_step = np.diff(np.r_[0.0, recall])
    return float(np.sum(recall_step * precision))


@dataclass(frozen=True)
class MeanAP:
    value: float                         # mean over the evaluated classes (NaN if none)
    per_class: dict[int, float]          # class index -> AP, evaluated classes only
    skipped: tuple[int, ...] = field(default=())  # classes absent from the ground truth


def mean_average_precision(probs, labels, classes=None) -> MeanAP:
    """Mean over `classes` (default all columns) of one-vs-rest AP."""
    probs, labels = _clean(probs, labels)
    classes = range(probs.shape[1]) if classes is None else classes
    per_class, skipped = {}, []
    for c in classes:
        positive = labels == c
        if not positive.any():
            skipped.append(int(c))
            continue
        per_class[int(c)] = average_precision(probs[:, c], positive)
    value = float(np.mean(list(per_class.values()))) if per_class else float("nan")
    return MeanAP(value=value, per_class=per_class, skipped=tuple(skipped))


def response_map(probs, labels) -> MeanAP:
    """Per-frame mAP of the response: mean of AP(Go) and AP(Stop)."""
    return mean_average_precision(probs, labels, classes=(0, 1))


def intention_map(probs, labels, include_background: bool = True) -> MeanAP:
    """mAP over the intention classes (class 0 = background included by default)."""
    n_classes = np.asarray(probs).shape[1]
    start = 0 if include_background else 1
    return mean_average_precision(probs, labels, classes=range(start, n_classes))


def response_metrics(probs, labels) -> dict[str, float]:
    """All response metrics of Table 1 (perplexity in nats, accuracies and mAP as fractions)."""
    nll = perplexity(probs, labels)
    return {
        TR.METRIC_PERPLEXITY: nll,
        TR.METRIC_PERPLEXITY_EXP: float(np.exp(nll)),
        TR.METRIC_MACRO_ACCURACY: macro_accuracy(probs, labels),
        TR.METRIC_MICRO_ACCURACY: micro_accuracy(probs, labels),
        TR.METRIC_RESPONSE_MAP: response_map(probs, labels).value,
    }
