"""Frame-level risk-object metrics (RiskBench style, beyond the paper; docs/METRICS.md).

Table 4 asks "is the one pick right on a Stop frame"; a deployed risk
detector is also judged on how often it flags the wrong object and how often
it raises an alarm while the driver simply goes.  Per scored frame a *rule*
flags a set of objects (possibly empty):

- ``bcp``: the model predicts Stop (P(go) < ``go_threshold``) and removing the
  object raises P(go) by more than ``delta`` (the rule of the BCP port in
  RiskBench: 0.5 and 0.2);
- ``nearest_range``: every candidate within ``range_m`` of the ego (RiskBench's
  "range" baseline: 10 m).

Inside Stop frames the ground truth is the frame's risk box (if it has one): a
flagged object is a true positive when its IoU with it is strictly greater than
``match_iou`` (at most one per frame), otherwise a false positive; a Stop frame
whose risk object is not flagged is a false negative.  On Go frames any flag
is a false alarm; the rate is the share of Go frames with at least one flag.
Pure numpy; boxes xyxy in one pixel frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from stages.metrics.droid import box_iou


@dataclass(frozen=True)
class FrameCounts:
    stop_frames: int
    go_frames: int
    true_positive: int
    false_positive: int      # flagged, not the risk object (Stop frames)
    false_negative: int      # Stop frames with a risk box whose object was not flagged
    false_alarm_frames: int  # Go frames with at least one flag

    @property
    def precision(self) -> float:
        d = self.true_positive + self.false_positive
        return self.true_positive / d if d else float("nan")

    @property
    def recall(self) -> float:
        d = self.true_positive + self.false_negative
        return self.true_positive / d if d else float("nan")

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if np.isfinite(p) and np.isfinite(r) and (p + r) > 0 else float("nan")

    @property
    def false_alarm_rate(self) -> float:
        return self.false_alarm_frames / self.go_frames if self.go_frames else float("nan")


def frame_counts(stop: Sequence[bool], gt_boxes: np.ndarray, flagged: Sequence[np.ndarray],
                 match_iou: float = 0.5) -> FrameCounts:
    """Pool the frames.  stop (F,) bool response; gt_boxes (F, 4) (NaN row = no risk box);
    flagged: F arrays (M_f, 4) of the boxes the rule flags in each frame."""
    stop = np.asarray(stop, bool).reshape(-1)
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    if len(flagged) != len(stop) or len(gt) != len(stop):
        raise ValueError(f"frame_counts: {len(stop)} frames, {len(gt)} boxes, {len(flagged)} flag lists")
    tp = fp = fn = alarms = 0
    for is_stop, g, boxes in zip(stop, gt, flagged):
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if not is_stop:
            alarms += int(len(boxes) > 0)
            continue
        has_gt = bool(np.all(np.isfinite(g)))
        hit = box_iou(boxes, g[None])[:, 0] > match_iou if has_gt and len(boxes) else np.zeros(len(boxes), bool)
        matched = bool(hit.any())
        tp += int(matched)
        fp += int(len(boxes) - int(matched))
        fn += int(has_gt and not matched)
    return FrameCounts(stop_frames=int(stop.sum()), go_frames=int((~stop).sum()), true_positive=tp,
                       false_positive=fp, false_negative=fn, false_alarm_frames=alarms)


def bcp_flags(go_baseline: np.ndarray, go_removed: np.ndarray, go_threshold: float = 0.5,
              delta: float = 0.2) -> np.ndarray:
    """(N,) bool: the BCP rule for the objects of one frame (see module note)."""
    base = np.asarray(go_baseline, dtype=np.float64)
    return (base < go_threshold) & (np.asarray(go_removed, dtype=np.float64) - base > delta)


def range_flags(distance: np.ndarray, range_m: float = 10.0) -> np.ndarray:
    """(N,) bool: within ``range_m`` of the ego (NaN distance: not flagged)."""
    d = np.asarray(distance, dtype=np.float64)
    return np.isfinite(d) & (d <= range_m)
