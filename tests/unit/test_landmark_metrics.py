"""Landmark detection F1@beta with one-to-one matching within a name."""

from __future__ import annotations

import pytest

from breathvl.metrics.landmark_metrics import (
    LandmarkCounts,
    landmark_f1,
    landmark_threshold_px,
    match_landmarks,
)


def test_optimal_matching_beats_greedy_nearest():
    gt = [("RB1", 0.0, 0.0), ("RB1", 10.0, 0.0)]
    pred = [("RB1", 4.5, 0.0), ("RB1", -6.0, 0.0)]
    # greedy nearest takes (4.5 -> 0, d 4.5) first, leaving (-6 -> 10, d 16): 1 hit;
    # the one-to-one assignment (4.5 -> 10, d 5.5) and (-6 -> 0, d 6) gives 2 hits
    c = match_landmarks(gt, pred, threshold_px=6.0)
    assert (c.tp, c.fp, c.fn) == (2, 0, 0)


def test_matching_maximizes_hits_not_the_summed_distance():
    gt = [("LB6", 0.0, 0.0), ("LB6", 2.5, 0.0)]
    pred = [("LB6", 1.0, 0.0), ("LB6", -10.0, 0.0)]
    # minimum summed distance pairs 1.0 -> 2.5 (1.5) and -10 -> 0 (10): no hit at 1 px;
    # pairing 1.0 -> 0 (d 1.0) is a hit
    c = match_landmarks(gt, pred, threshold_px=1.0)
    assert (c.tp, c.fp, c.fn) == (1, 1, 1)


def test_only_landmarks_of_the_same_name_match():
    c = match_landmarks([("RMB", 50.0, 50.0)], [("LMB", 50.0, 50.0)], threshold_px=20.0)
    assert (c.tp, c.fp, c.fn) == (0, 1, 1)


def test_a_prediction_matches_at_most_one_ground_truth():
    c = match_landmarks([("RUL", 10.0, 10.0), ("RUL", 11.0, 10.0)], [("RUL", 10.5, 10.0)],
                        threshold_px=5.0)
    assert (c.tp, c.fp, c.fn) == (1, 0, 1)


@pytest.mark.parametrize(("beta", "dx", "dy", "hit"), [
    (0.1, 12.0, 16.0, True),     # distance 20 = 0.1 * 200: on the boundary, a hit
    (0.1, 12.0, 16.05, False),   # just beyond
    (1.0, 120.0, 160.0, True),   # distance 200 = 1 * min(200, 300)
    (1.0, 120.0, 160.5, False),
])
def test_hit_radius_is_beta_times_the_short_image_side_inclusive(beta, dx, dy, hit):
    thr = landmark_threshold_px(beta, width=300, height=200)
    assert thr == pytest.approx(beta * 200)
    c = match_landmarks([("RLL", 5.0, 5.0)], [("RLL", 5.0 + dx, 5.0 + dy)], thr)
    assert c.tp == int(hit)


def test_f1_is_micro_over_frames():
    frames = [
        ([("A", 0.0, 0.0), ("B", 50.0, 0.0), ("C", 90.0, 0.0)],
         [("A", 1.0, 0.0), ("B", 50.0, 1.0), ("C", 91.0, 0.0)]),  # 3 TP
        ([("A", 0.0, 0.0)], []),                                   # 1 FN
    ]
    # micro: 2*3 / (2*3 + 0 + 1) = 6/7 (the mean of per-frame F1 would be 0.5)
    f1, counts = landmark_f1(frames, threshold_px=5.0)
    assert counts == LandmarkCounts(3, 0, 1)
    assert f1 == pytest.approx(6 / 7)


def test_f1_is_one_when_there_is_nothing_to_find_and_nothing_predicted():
    f1, counts = landmark_f1([([], []), ([], [])], threshold_px=5.0)
    assert f1 == 1.0 and counts == LandmarkCounts(0, 0, 0)


def test_f1_is_zero_with_only_false_positives():
    f1, _ = landmark_f1([([], [("A", 1.0, 1.0)])], threshold_px=5.0)
    assert f1 == 0.0
