import numpy as np
import pytest

from stages.metrics.droid import (
    IOU_THRESHOLDS,
    accuracy_at_iou,
    box_iou,
    droid_accuracy,
    match_instances,
    paired_iou,
    summarize_agreement,
    window_agreement,
)


def test_thresholds_are_the_papers_ten():
    assert IOU_THRESHOLDS == (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)


def test_box_iou_hand_made():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 5, 10]])
    iou = box_iou(a, b)[0]
    assert iou == pytest.approx([1.0, 50 / 150, 0.0, 0.5])


def test_degenerate_and_nan_boxes_give_zero():
    a = np.array([[0, 0, 0, 10], [np.nan, 0, 1, 1]])
    b = np.array([[0, 0, 10, 10]])
    assert box_iou(a, b)[:, 0].tolist() == [0.0, 0.0]


def test_iou_exactly_at_threshold_is_not_correct():
    # gt [0,0,10,10], pred [0,0,5,10]: IoU exactly 0.5 -> wrong at 0.5 (strictly greater)
    iou = paired_iou(np.array([[0, 0, 5, 10]]), np.array([[0, 0, 10, 10]]))
    assert iou[0] == 0.5
    assert accuracy_at_iou(iou, 0.5) == 0.0
    # pred [0,0,7.5,10] IoU exactly 0.75 -> right at 0.5, wrong at 0.75
    iou = paired_iou(np.array([[0, 0, 7.5, 10]]), np.array([[0, 0, 10, 10]]))
    assert iou[0] == 0.75
    assert accuracy_at_iou(iou, 0.5) == 1.0
    assert accuracy_at_iou(iou, 0.75) == 0.0


def test_droid_accuracy_on_hand_made_ious():
    ious = [1.0, 0.76, 0.5, 0.0]
    acc = droid_accuracy(ious)
    assert acc.n == 4
    assert acc.acc_50 == 0.5  # 1.0 and 0.76
    assert acc.acc_75 == 0.5
    # thresholds 0.5..0.75: 2 correct; 0.8..0.95: 1 correct
    assert acc.macc == pytest.approx((6 * 0.5 + 4 * 0.25) / 10)
    assert len(acc.curve) == 10
    assert np.isnan(droid_accuracy([]).macc)


def test_match_instances_one_to_one():
    pred = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [50, 50, 60, 60]])
    gt = np.array([[0, 0, 10, 10], [50, 50, 61, 60]])
    m = match_instances(pred, gt)
    assert m[0] == 0 and m[2] == 1 and m[1] == -1


def test_agreement_top1_precision_recall():
    gt = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]])
    gt_causal = np.array([True, True, False])
    pred = gt.copy()
    # ranks the non-causal object first; predicts objects 0 and 2 causal
    w = window_agreement(pred, np.array([0.5, 0.1, 0.9]), np.array([True, False, True]), gt, gt_causal)
    assert not w.top1_correct and w.true_positive == 1 and w.predicted == 2 and w.causal == 2
    w2 = window_agreement(pred, np.array([0.9, 0.1, 0.2]), np.array([True, False, False]), gt, gt_causal)
    assert w2.top1_correct
    none = window_agreement(pred, np.array([0.9, 0.1, 0.2]), np.array([True, False, False]), gt,
                            np.zeros(3, bool))
    s = summarize_agreement([w, w2, none])
    assert s.n == 2 and s.top1 == 0.5 and s.multi_causal == 2
    assert s.precision == pytest.approx(2 / 3) and s.recall == pytest.approx(2 / 4)
