"""The pure parts of ``breathvl perception eval``: depth errors, latency summary,
landmark scoring and the depth.npz checks. Expected numbers are worked out by hand
in the comments."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from breathvl.errors import BreathVLError, InvalidCase
from breathvl.evaluation.perception import read_depth_npz
from breathvl.evaluation.perception_report import format_perception
from breathvl.evaluation.perception_scores import (
    LANDMARK_THRESHOLD,
    depth_case_scores,
    depth_errors,
    keep_confident,
    landmark_case_scores,
    landmark_frame_counts,
    latency_summary,
    summarize_cases,
)
from breathvl.metrics.landmark_metrics import LandmarkCounts
from breathvl.perception.base import LandmarkDetection
from breathvl.perception.providers import parse_providers
from breathvl.tracking.tracker import TrackerSettings

# -- depth_errors ------------------------------------------------------------------------


def test_depth_errors_three_pixels_by_hand() -> None:
    # gt (1, 2, 4), pred constant 1: s = median(gt)/median(pred) = 2, s·pred = 2 everywhere
    # abs_rel = (|2-1|/1 + 0/2 + |2-4|/4) / 3 = (1 + 0 + 0.5) / 3 = 0.5
    # ratios max(2/1, 1/2) = 2, 1, 2 -> only the middle pixel is < 1.25: delta1 = 1/3
    abs_rel, delta1 = depth_errors(np.ones((1, 3)), np.array([[1.0, 2.0, 4.0]]))
    assert abs_rel == pytest.approx(0.5)
    assert delta1 == pytest.approx(1 / 3)


def test_depth_errors_two_pixels_by_hand() -> None:
    # gt (1, 1.2), pred (1, 1): s = 1.1 / 1; s·pred = 1.1
    # abs_rel = (0.1/1 + 0.1/1.2) / 2 = 0.0916667; ratios 1.1 and 1.2/1.1 = 1.09 -> delta1 = 1
    abs_rel, delta1 = depth_errors(np.array([[1.0, 1.0]]), np.array([[1.0, 1.2]]))
    assert abs_rel == pytest.approx((0.1 + 0.1 / 1.2) / 2)
    assert delta1 == 1.0


def test_depth_errors_are_scale_invariant() -> None:
    rng = np.random.default_rng(3)
    gt = rng.uniform(5.0, 80.0, (20, 30))
    pred = gt * rng.uniform(0.7, 1.4, gt.shape)
    a = depth_errors(pred, gt)
    b = depth_errors(pred * 7.0, gt)
    assert b[0] == pytest.approx(a[0], rel=1e-12) and b[1] == a[1]
    assert 0.0 < a[0] < 1.0 and 0.0 < a[1] < 1.0


def test_depth_errors_ignore_invalid_pixels() -> None:
    # the three-pixel case above, padded with pixels that must not count: no ground truth
    # (0, nan, inf), an estimate that is 0, negative, nan or inf
    gt = np.array([[1.0, 2.0, 4.0, 0.0, np.nan, np.inf, 3.0, 3.0, 3.0, 3.0]])
    pred = np.array([[1.0, 1.0, 1.0, 5.0, 5.0, 5.0, 0.0, -1.0, np.nan, np.inf]])
    abs_rel, delta1 = depth_errors(pred, gt)
    assert abs_rel == pytest.approx(0.5)
    assert delta1 == pytest.approx(1 / 3)


def test_depth_errors_of_a_frame_without_valid_pixels_are_nan() -> None:
    abs_rel, delta1 = depth_errors(np.ones((4, 4)), np.zeros((4, 4)))
    assert math.isnan(abs_rel) and math.isnan(delta1)


def test_depth_errors_refuse_maps_of_another_shape() -> None:
    with pytest.raises(BreathVLError, match=r"shape \(4, 5\).*\(4, 4\)"):
        depth_errors(np.ones((4, 5)), np.ones((4, 4)))


def test_depth_case_scores_skip_frames_without_valid_pixels() -> None:
    s = depth_case_scores([(0.2, 0.8), (math.nan, math.nan), (0.4, 0.6)])
    assert s["abs_rel"] == pytest.approx(0.3) and s["delta1"] == pytest.approx(0.7)
    assert s["frames"] == 2 and s["skipped_frames"] == 1


def test_depth_case_scores_of_only_skipped_frames_are_nan() -> None:
    s = depth_case_scores([(math.nan, math.nan)])
    assert math.isnan(s["abs_rel"]) and math.isnan(s["delta1"])
    assert s["frames"] == 0 and s["skipped_frames"] == 1


def test_summarize_cases_is_the_mean_and_population_std_over_cases() -> None:
    per_case = {"a": {"abs_rel": 0.1, "delta1": 0.9}, "b": {"abs_rel": 0.3, "delta1": math.nan}}
    s = summarize_cases(per_case, ("abs_rel", "delta1"))
    assert s["abs_rel"] == pytest.approx(0.2) and s["std"]["abs_rel"] == pytest.approx(0.1)
    assert s["delta1"] == pytest.approx(0.9)  # the nan case is left out
    assert s["per_case"]["b"]["abs_rel"] == 0.3


# -- latency -----------------------------------------------------------------------------


def test_latency_summary_percentiles_by_hand() -> None:
    # 1..100 ms: p50 at rank 49.5 -> 50.5; p95 at rank 0.95 * 99 = 94.05 -> 95.05
    s = latency_summary([float(v) for v in range(100, 0, -1)])
    assert s == {"p50": pytest.approx(50.5), "p95": pytest.approx(95.05), "n": 100}


def test_latency_summary_of_no_calls_is_none() -> None:
    assert latency_summary([]) == {"p50": None, "p95": None, "n": 0}


# -- landmarks ---------------------------------------------------------------------------


def test_landmark_threshold_is_the_trackers() -> None:
    assert LANDMARK_THRESHOLD == TrackerSettings().landmark_threshold == 0.5


def test_keep_confident_keeps_visibility_above_the_threshold_as_the_tracker() -> None:
    dets = [LandmarkDetection("RMB", 1, 1, 0.9), LandmarkDetection("LMB", 1, 1, 0.5),
            LandmarkDetection("RUL", 1, 1, 0.2)]
    assert [d.name for d in keep_confident(dets)] == ["RMB"]


def test_landmark_scoring_of_a_hand_made_frame() -> None:
    # 200 x 200 px: hit radius 20 px at beta 0.1, 200 px at beta 1
    gt = [LandmarkDetection("RMB", 50, 50, 1.0), LandmarkDetection("LMB", 150, 50, 1.0)]
    pred = keep_confident([
        LandmarkDetection("RMB", 55, 50, 0.9),    # 5 px off: a hit at both betas
        LandmarkDetection("LMB", 150, 120, 0.8),  # 70 px off: a hit only at beta 1
        LandmarkDetection("RUL", 10, 10, 0.3)])   # below the threshold: dropped
    c = landmark_frame_counts(gt, pred, 200, 200)
    assert c[0.1] == LandmarkCounts(tp=1, fp=1, fn=1)
    assert c[1.0] == LandmarkCounts(tp=2, fp=0, fn=0)
    s = landmark_case_scores(c, frames=1)
    assert s["f1_0.1"] == pytest.approx(0.5)  # 2·1 / (2·1 + 1 + 1)
    assert s["f1_1"] == 1.0
    assert s["precision_0.1"] == 0.5 and s["recall_0.1"] == 0.5
    assert s["counts_0.1"] == {"tp": 1, "fp": 1, "fn": 1} and s["frames"] == 1


def test_landmark_hit_radius_uses_the_shorter_side() -> None:
    # 400 x 100 px: beta 0.1 -> 10 px; a prediction 15 px off misses, 9 px off hits
    gt = [LandmarkDetection("RMB", 200, 50, 1.0)]
    assert landmark_frame_counts(gt, [LandmarkDetection("RMB", 215, 50, 1.0)],
                                 400, 100)[0.1].tp == 0
    assert landmark_frame_counts(gt, [LandmarkDetection("RMB", 209, 50, 1.0)],
                                 400, 100)[0.1].tp == 1


def test_landmark_scores_of_a_case_without_scored_frames_are_nan_not_one() -> None:
    s = landmark_case_scores({}, frames=0)
    assert math.isnan(s["f1_0.1"]) and math.isnan(s["f1_1"])


# -- depth.npz, providers, table ---------------------------------------------------------


def test_read_depth_npz_checks_frames_and_size(tmp_path: Path) -> None:
    p = tmp_path / "depth.npz"
    np.savez_compressed(p, depth=np.ones((3, 4, 5), np.float16))
    assert read_depth_npz(p, 3, 5, 4).shape == (3, 4, 5)
    with pytest.raises(InvalidCase, match="holds 3 depth maps but the case has 4 frames"):
        read_depth_npz(p, 4, 5, 4)
    with pytest.raises(InvalidCase, match="5x4 px depth maps but the video is 6x4 px"):
        read_depth_npz(p, 3, 6, 4)


def test_read_depth_npz_names_a_missing_array_and_a_broken_file(tmp_path: Path) -> None:
    p = tmp_path / "depth.npz"
    np.savez_compressed(p, z=np.ones((1, 2, 2)))
    with pytest.raises(InvalidCase, match="no array 'depth' .*it has z"):
        read_depth_npz(p, 1, 2, 2)
    p.write_bytes(b"not a zip")
    with pytest.raises(InvalidCase, match="not a readable .npz"):
        read_depth_npz(p, 1, 2, 2)


def test_parse_providers() -> None:
    assert parse_providers(None) is None
    assert parse_providers("CUDAExecutionProvider, CPUExecutionProvider") == [
        "CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(BreathVLError, match="at least one provider"):
        parse_providers(" , ")


def test_parse_providers_reads_blank_text_as_the_default_where_asked() -> None:
    # the perception service's BREATHVL_ONNX_PROVIDERS and `breathvl track --providers`
    assert parse_providers("", blank_is_default=True) is None
    assert parse_providers(" , ", blank_is_default=True) is None
    assert parse_providers("CPUExecutionProvider ,", blank_is_default=True) == [
        "CPUExecutionProvider"]
    with pytest.raises(BreathVLError, match="at least one provider"):
        parse_providers("")


def test_format_perception_shows_every_backend_and_dashes_for_missing_values() -> None:
    lm = {"f1_0.1": 0.25, "f1_1": 0.5, "precision_0.1": 1.0, "recall_0.1": math.nan,
          "precision_1": 1.0, "recall_1": 0.5, "frames": 3, "std": {"f1_0.1": 0.0}}
    report = {
        "depth": {"shading": {"abs_rel": 0.125, "delta1": 0.875, "frames": 3,
                              "skipped_frames": 1, "std": {"abs_rel": 0.0}}},
        "landmarks": {"lumens": lm},
        "latency_ms": {"depth/shading": {"p50": 1.0, "p95": 2.0, "n": 3}},
        "cases": ["/x/case_a"], "frames_limit": 5}
    md = format_perception(report)
    assert "| shading | 0.125 ± 0.000 | 0.875 | 3 | 1 | 1.0/2.0 |" in md
    assert "| lumens | 0.250 ± 0.000 | 0.500 | 1.000 | – | 1.000 | 0.500 | 3 | – |" in md
    assert "first 5 frames" in md


def test_pinhole_map_of_a_camera_without_distortion_is_the_identity() -> None:
    # the corner-origin K is shifted to OpenCV's centre origin: pixel (i, j) samples (j, i)
    from breathvl.evaluation.perception_scores import pinhole_map, to_pinhole
    from breathvl.geometry import Intrinsics

    k = Intrinsics(fx=50.0, fy=50.0, cx=20.0, cy=15.0, width=40, height=30)
    mx, my = pinhole_map(k)
    yy, xx = np.mgrid[0:30, 0:40]
    np.testing.assert_allclose(mx, xx, atol=1e-3)
    np.testing.assert_allclose(my, yy, atol=1e-3)
    depth = np.random.default_rng(0).uniform(1, 2, (30, 40)).astype(np.float32)
    np.testing.assert_allclose(to_pinhole(depth, (mx, my)), depth, atol=1e-3)
