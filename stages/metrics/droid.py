"""DROID risk-object metrics (paper §6.3, docs/METRICS.md) and SynthHDD counterfactual agreement.

Accuracy at an IoU threshold: a window's pick is correct when
``IoU(selected box, ground-truth box) > threshold`` — strictly greater, so an
IoU of exactly 0.5 is *not* correct at 0.5 (paper: "larger than a predefined
threshold").  mAcc is the mean accuracy over the ten thresholds 0.5:0.05:0.95.
A window where the method picked nothing (no detection) counts as wrong: its
IoU is 0.

Counterfactual agreement (SynthHDD only): the ground truth says, for every
object visible at the window's last frame, whether removing it from the
simulation makes the ego not stop (``causal``).  Tracklets are matched one to
one to ground-truth instances by IoU (Hungarian on 1 − IoU, pairs with IoU not
strictly greater than ``min_iou`` left unmatched: the same convention as the
accuracy).  Then per window:

- top-1: the highest-ranked tracklet is matched to a causal instance;
- precision / recall of the *predicted causal set*, summed over windows
  (micro), so windows with several causal objects weigh by their objects.
  The caller chooses the set: the top-k ranked, or the "go flip" set
  (`go_flip`: removal turns the model's Stop into Go).

Frame-level helpers for Table 4: `correct_at_thresholds`, and
`candidate_ceiling` (the perception ceiling -- is some candidate good enough
-- and the chance level of a uniform pick among the candidates).

All functions are numpy-only and take boxes as ``(N, 4)`` xyxy in one pixel
frame (source px in the pipeline).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

# 0.5, 0.55, ..., 0.95 — rounded so that 0.7 is 0.7, not 0.7000000000000001
IOU_THRESHOLDS = tuple(float(t) for t in np.round(np.arange(0.5, 0.951, 0.05), 2))


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of boxes ``a (N, 4)`` and ``b (M, 4)`` xyxy -> ``(N, M)``.

    Degenerate boxes (zero area) and NaN boxes give IoU 0.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ix1 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy1 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix2 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.nan_to_num(iou, nan=0.0)


def paired_iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Row-wise IoU of ``pred (W, 4)`` against ``gt (W, 4)`` -> ``(W,)``; NaN pred -> 0."""
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    if pred.shape != gt.shape:
        raise ValueError(f"paired_iou: pred {pred.shape} and gt {gt.shape} differ")
    if len(pred) == 0:
        return np.zeros(0)
    return np.array([box_iou(p[None], g[None])[0, 0] for p, g in zip(pred, gt)])


def accuracy_at_iou(ious: Sequence[float], threshold: float) -> float:
    """Fraction of windows with IoU strictly greater than ``threshold`` (NaN if none)."""
    ious = np.asarray(ious, dtype=np.float64)
    if ious.size == 0:
        return float("nan")
    return float(np.mean(ious > threshold))


def accuracy_curve(ious: Sequence[float], thresholds: Sequence[float] = IOU_THRESHOLDS) -> np.ndarray:
    """Accuracy at each threshold -> ``(len(thresholds),)``."""
    return np.array([accuracy_at_iou(ious, t) for t in thresholds])


@dataclass(frozen=True)
class DroidAccuracy:
    n: int
    acc_50: float
    acc_75: float
    macc: float
    curve: tuple[float, ...]  # accuracy at IOU_THRESHOLDS


def droid_accuracy(ious: Sequence[float]) -> DroidAccuracy:
    """Acc@0.5, Acc@0.75 and mAcc (mean over IOU_THRESHOLDS) of per-window IoUs."""
    ious = np.asarray(ious, dtype=np.float64)
    curve = accuracy_curve(ious)
    return DroidAccuracy(
        n=int(ious.size),
        acc_50=accuracy_at_iou(ious, 0.5),
        acc_75=accuracy_at_iou(ious, 0.75),
        macc=float(np.mean(curve)) if ious.size else float("nan"),
        curve=tuple(float(c) for c in curve),
    )


def match_instances(pred_boxes: np.ndarray, gt_boxes: np.ndarray, min_iou: float = 0.5) -> np.ndarray:
    """One-to-one match of predictions to ground-truth instances by IoU.

    Returns ``(N,)`` int: index into ``gt_boxes`` for each prediction, -1 if unmatched.
    """
    pred_boxes = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    from scipy.optimize import linear_sum_assignment

    match = np.full(len(pred_boxes), -1, dtype=np.int64)
    if len(pred_boxes) == 0 or len(gt_boxes) == 0:
        return match
    iou = box_iou(pred_boxes, gt_boxes)
    rows, cols = linear_sum_assignment(1.0 - iou)
    keep = iou[rows, cols] > min_iou
    match[rows[keep]] = cols[keep]
    return match


def correct_at_thresholds(ious: Sequence[float], thresholds: Sequence[float] = IOU_THRESHOLDS) -> np.ndarray:
    """(F, len(thresholds)) bool: IoU strictly greater than each threshold."""
    return np.asarray(ious, dtype=np.float64).reshape(-1, 1) > np.asarray(thresholds, dtype=np.float64)[None]


def candidate_ceiling(candidate_ious: Sequence[np.ndarray],
                      thresholds: Sequence[float] = IOU_THRESHOLDS) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, from the IoUs of its candidates with the ground truth:
    (ceiling (F, K) bool: some candidate is correct at the threshold,
     chance (F, K) float: the share of candidates that are -- the expected accuracy of a
     uniform pick; 0 for a frame without candidates)."""
    t = np.asarray(thresholds, dtype=np.float64)
    ceiling = np.zeros((len(candidate_ious), len(t)), bool)
    chance = np.zeros((len(candidate_ious), len(t)))
    for i, ious in enumerate(candidate_ious):
        ious = np.asarray(ious, dtype=np.float64).reshape(-1)
        if ious.size:
            hit = ious[:, None] > t[None]
            ceiling[i] = hit.any(axis=0)
            chance[i] = hit.mean(axis=0)
    return ceiling, chance


def go_flip(go_baseline: np.ndarray, go_removed: np.ndarray) -> np.ndarray:
    """(N,) bool: the removal turns the model's Stop (P(go) < 0.5) into Go (P(go) >= 0.5)."""
    return (np.asarray(go_baseline, dtype=np.float64) < 0.5) & (np.asarray(go_removed, dtype=np.float64) >= 0.5)


@dataclass(frozen=True)
class WindowAgreement:
    top1_correct: bool
    true_positive: int   # predicted causal and matched to a causal instance
    predicted: int       # size of the predicted causal set
    causal: int          # number of causal ground-truth instances


def window_agreement(
    pred_boxes: np.ndarray,
    scores: np.ndarray,
    predicted_causal: np.ndarray,
    gt_boxes: np.ndarray,
    gt_causal: np.ndarray,
    min_iou: float = 0.5,
) -> WindowAgreement:
    """Agreement of one window's ranking with its counterfactual ground truth.

    pred_boxes (N, 4) tracklet boxes; scores (N,) higher = more risky;
    predicted_causal (N,) bool; gt_boxes (M, 4); gt_causal (M,) bool.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    predicted_causal = np.asarray(predicted_causal, dtype=bool).reshape(-1)
    gt_causal = np.asarray(gt_causal, dtype=bool).reshape(-1)
    match = match_instances(pred_boxes, gt_boxes, min_iou)
    hit = np.array([m >= 0 and gt_causal[m] for m in match], dtype=bool)
    top1 = bool(len(scores) > 0 and hit[int(np.argmax(scores))])
    return WindowAgreement(
        top1_correct=top1,
        true_positive=int(np.sum(hit & predicted_causal)),
        predicted=int(np.sum(predicted_causal)),
        causal=int(np.sum(gt_causal)),
    )


@dataclass(frozen=True)
class Agreement:
    n: int              # windows with at least one causal instance
    top1: float
    precision: float    # micro over windows; NaN if nothing predicted
    recall: float       # micro over windows; NaN if nothing causal
    multi_causal: int   # windows with more than one causal instance
    no_causal: int      # windows whose counterfactual has no causal object (skipped)


def summarize_agreement(windows: Sequence[WindowAgreement]) -> Agreement:
    """Pool per-window agreement; windows with no causal instance are skipped (nothing to
    find) and counted in ``no_causal``."""
    used = [w for w in windows if w.causal > 0]
    tp = sum(w.true_positive for w in used)
    pred = sum(w.predicted for w in used)
    causal = sum(w.causal for w in used)
    return Agreement(
        n=len(used),
        top1=float(np.mean([w.top1_correct for w in used])) if used else float("nan"),
        precision=tp / pred if pred else float("nan"),
        recall=tp / causal if causal else float("nan"),
        multi_causal=sum(1 for w in used if w.causal > 1),
        no_causal=len(windows) - len(used),
    )
