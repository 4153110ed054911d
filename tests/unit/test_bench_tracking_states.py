"""The bench report's error per tracking state, from hand-made per-case metrics."""

from __future__ import annotations

from typing import Any

import pytest

from breathvl.evaluation.bench import format_bench, tracking_state_summary
from breathvl.metrics.evaluate import METRIC_KEYS


def _state(frames: int, fraction: float, mean: float | None) -> dict[str, object]:
    return {"frames": frames, "fraction": fraction, "trans_mean_mm": mean,
            "trans_median_mm": None if mean is None else mean - 1.0}


CASE_A = {"by_tracking_state": {"tracking": _state(80, 0.8, 2.0),
                                "uncertain": _state(20, 0.2, 10.0),
                                "lost": _state(0, 0.0, None)}}
CASE_B = {"by_tracking_state": {"tracking": _state(60, 0.6, 4.0),
                                "uncertain": _state(10, 0.1, 20.0),
                                "lost": _state(30, 0.3, 40.0)}}


def test_state_summary_sums_frames_and_averages_cases() -> None:
    s = tracking_state_summary([CASE_A, CASE_B, {"ate_trans_mm": 1.0}])
    assert s is not None
    assert s["tracking"] == {"frames": 140, "fraction": pytest.approx(0.7),
                             "trans_mean_mm": pytest.approx(3.0),
                             "trans_median_mm": pytest.approx(2.0)}
    # case A has no lost frame: left out of the lost error, not counted as 0 mm
    assert s["lost"]["frames"] == 30 and s["lost"]["trans_mean_mm"] == pytest.approx(40.0)
    assert s["lost"]["fraction"] == pytest.approx(0.15)
    assert tracking_state_summary([{"ate_trans_mm": 1.0}]) is None


def test_bench_md_has_a_state_table_only_for_methods_with_states() -> None:
    empty = {k: None for k in METRIC_KEYS}
    timing = {s: {"p50": 1.0, "p95": 2.0} for s in ("perception", "registration", "semantic",
                                                      "frame")}

    def method(per_case: dict[str, object]) -> dict[str, object]:
        out = {"per_case": per_case, "mean": empty, "std": empty, "timing_ms": timing,
               "fps": 10.0}
        states = tracking_state_summary(list(per_case.values()))  # type: ignore[arg-type]
        if states is not None:
            out["by_tracking_state"] = states
        return out

    report: dict[str, Any] = {"machine": {}, "cases": ["a", "b"], "methods": {
        "breath-vl": method({"a": dict(empty), "b": dict(empty)}),
        "new": method({"a": {**empty, **CASE_A}, "b": {**empty, **CASE_B}})}}
    md = format_bench(report)
    assert "## Error per tracking state" in md
    rows = [ln for ln in md.splitlines() if ln.startswith("| new | 70.0 |")]
    assert rows == ["| new | 70.0 | 3.00 | 15.0 | 15.00 | 15.0 | 40.00 |"]
    assert not any(ln.startswith("| breath-vl | ") and "70.0" in ln for ln in md.splitlines())
    assert format_bench({**report, "methods": {"breath-vl": report["methods"]["breath-vl"]}}
                        ).count("tracking state") == 0
