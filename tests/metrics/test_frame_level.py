"""Frame-level (RiskBench-style) counts on hand-made frames."""
import numpy as np
import pytest

from stages.metrics.frame_level import bcp_flags, frame_counts, range_flags

GT = (0, 0, 10, 10)
NAN = (np.nan,) * 4


def test_counts_precision_recall_f1_and_false_alarms():
    stop = [True, True, True, False, False]
    gt = np.array([GT, GT, NAN, NAN, NAN], float)
    flagged = [np.array([GT, (20, 20, 30, 30)]),  # TP + FP
               np.zeros((0, 4)),                  # FN
               np.array([(5, 5, 9, 9)]),          # FP (no risk box on this Stop frame)
               np.array([GT]),                    # false alarm
               np.zeros((0, 4))]
    c = frame_counts(stop, gt, flagged)
    assert (c.true_positive, c.false_positive, c.false_negative) == (1, 2, 1)
    assert c.precision == pytest.approx(1 / 3) and c.recall == pytest.approx(0.5)
    assert c.f1 == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5))
    assert (c.stop_frames, c.go_frames, c.false_alarm_frames, c.false_alarm_rate) == (3, 2, 1, 0.5)


def test_iou_of_exactly_the_threshold_is_no_match():
    half = np.array([(0, 0, 5, 10)])  # IoU 0.5 with GT
    c = frame_counts([True], np.array([GT], float), [half])
    assert c.true_positive == 0 and c.false_positive == 1 and c.false_negative == 1


def test_rules():
    assert bcp_flags(np.array([0.3, 0.3, 0.6]), np.array([0.51, 0.5, 0.9])).tolist() == [True, False, False]
    assert range_flags(np.array([9.9, 10.0, 10.1, np.nan])).tolist() == [True, True, False, False]
    empty = frame_counts([], np.zeros((0, 4)), [])
    assert np.isnan(empty.precision) and np.isnan(empty.false_alarm_rate)
