"""Branch accuracy, macro precision / recall / F1, insertion-depth MAE / RMSE."""

from __future__ import annotations

import math

import pytest

from breathvl.metrics.branch_metrics import branch_metrics, depth_errors


def test_macro_scores_of_a_hand_worked_confusion():
    gt = ["A", "A", "A", "B", "B", "C"]
    pred = ["A", "A", "B", "B", None, "A"]
    # A: TP 2 (frames 0, 1), FP 1 (frame 5), FN 1 (frame 2) -> P 2/3, R 2/3, F1 2/3
    # B: TP 1 (frame 3), FP 1 (frame 2), FN 1 (frame 4, no prediction) -> P, R, F1 1/2
    # C: TP 0, FP 0 (never predicted -> P 0), FN 1 -> P 0, R 0, F1 0
    # accuracy 3/6; macro P = R = F1 = (2/3 + 1/2 + 0) / 3 = 7/18
    m = branch_metrics(gt, pred)
    assert m.accuracy == pytest.approx(0.5)
    assert m.precision == pytest.approx(7 / 18)
    assert m.recall == pytest.approx(7 / 18)
    assert m.f1 == pytest.approx(7 / 18)
    assert m.frames == 6
    a, b, c = m.per_class["A"], m.per_class["B"], m.per_class["C"]
    assert (a.tp, a.fp, a.fn, a.support) == (2, 1, 1, 3)
    assert (b.tp, b.fp, b.fn) == (1, 1, 1)
    assert (c.tp, c.fp, c.fn, c.precision, c.recall) == (0, 0, 1, 0.0, 0.0)


def test_a_predicted_class_absent_from_the_ground_truth_joins_the_macro_average():
    # A: TP 1, FN 1 -> P 1, R 1/2, F1 2/3;  D (only predicted): FP 1 -> P 0, R 0, F1 0
    # macro P = 1/2, R = 1/4, F1 = 1/3 (mean of per-class F1, not F1 of macro P and R)
    m = branch_metrics(["A", "A"], ["A", "D"])
    assert set(m.per_class) == {"A", "D"}
    assert m.precision == pytest.approx(0.5)
    assert m.recall == pytest.approx(0.25)
    assert m.f1 == pytest.approx(1 / 3)
    assert m.accuracy == pytest.approx(0.5)


def test_no_prediction_is_wrong_but_no_false_positive():
    m = branch_metrics(["A", "A"], [None, None])
    assert m.accuracy == 0.0
    assert set(m.per_class) == {"A"}
    assert (m.per_class["A"].fp, m.per_class["A"].fn) == (0, 2)
    assert m.f1 == 0.0


def test_perfect_predictions_score_one():
    m = branch_metrics(["Trachea", "RMB", "RIB"], ["Trachea", "RMB", "RIB"])
    assert (m.accuracy, m.precision, m.recall, m.f1) == (1.0, 1.0, 1.0, 1.0)


def test_no_frames_gives_nan():
    m = branch_metrics([], [])
    assert math.isnan(m.accuracy) and math.isnan(m.f1) and m.frames == 0


def test_depth_errors_use_only_frames_with_the_right_branch():
    # frames 0 and 2 have the right branch: errors 0.5 - 0.2 = 0.3 and 0.8 - 0.9 = -0.1
    # MAE = 0.2, RMSE = sqrt((0.09 + 0.01) / 2) = sqrt(0.05); frame 1 (wrong branch) and
    # frame 3 (right branch, no predicted depth) are left out
    mae, rmse, n = depth_errors(["A", "A", "B", "B"], [0.2, 0.5, 0.9, 0.4],
                                ["A", "B", "B", "B"], [0.5, 0.5, 0.8, None])
    assert mae == pytest.approx(0.2)
    assert rmse == pytest.approx(math.sqrt(0.05))
    assert n == 2


def test_depth_errors_are_nan_without_a_right_branch():
    mae, rmse, n = depth_errors(["A"], [0.3], [None], [0.3])
    assert math.isnan(mae) and math.isnan(rmse) and n == 0
