"""summarize_values: the one percentile summary of bench, evaluations, track.json and
the client. Expected numbers are worked out by hand (numpy's linear percentiles:
position (n - 1) * q / 100 between the sorted values)."""

from __future__ import annotations

import math

import pytest

from breathvl.metrics.summary import summarize_values


def test_p50_p95_of_one_to_five_by_hand() -> None:
    # sorted 1..5: p50 at position 2 -> 3; p95 at position 3.8 -> 4 + 0.8 * (5 - 4) = 4.8
    s = summarize_values([5.0, 1.0, 4.0, 2.0, 3.0])
    assert list(s) == ["p50", "p95"]
    assert s["p50"] == 3.0 and s["p95"] == pytest.approx(4.8)


def test_statistics_come_in_the_order_asked_with_mean_and_max() -> None:
    s = summarize_values([1.0, 2.0, 6.0], ("p99", "mean", "max", "p0"))
    assert list(s) == ["p99", "mean", "max", "p0"]
    # p99 at position 1.98 -> 2 + 0.98 * (6 - 2) = 5.92
    assert s == {"p99": pytest.approx(5.92), "mean": 3.0, "max": 6.0, "p0": 1.0}


def test_no_values_give_the_empty_value() -> None:
    assert summarize_values([]) == {"p50": None, "p95": None}
    s = summarize_values([], ("p50", "mean"), empty=math.nan)
    assert list(s) == ["p50", "mean"] and all(math.isnan(v) for v in s.values())


def test_finite_only_leaves_out_nan_and_inf() -> None:
    values = [1.0, math.nan, 3.0, math.inf]
    assert summarize_values(values, ("mean", "max"), finite_only=True) == {"mean": 2.0,
                                                                          "max": 3.0}
    assert summarize_values([math.nan], finite_only=True) == {"p50": None, "p95": None}


def test_an_unknown_statistic_is_an_error_even_without_values() -> None:
    with pytest.raises(ValueError, match="unknown statistic"):
        summarize_values([1.0], ("median",))
    with pytest.raises(ValueError, match="unknown statistic"):
        summarize_values([], ("p101",))
