"""The bench's summary page (breathvl.evaluation.bench_summary) on hand-made reports."""

from __future__ import annotations

from pathlib import Path

import pytest

from breathvl.evaluation.bench import run_bench
from breathvl.evaluation.bench_summary import (
    divergence_ratios,
    format_summary,
    kind_means,
    worst_case,
)


def _row(per_case: dict[str, float]) -> dict:
    cases = {c: {"ate_trans_mm": v, "ate_rot_deg": 10.0, "sr5": 0.5, "sr10": 0.9,
                 "branch_acc": 0.8} for c, v in per_case.items()}
    n = len(per_case)
    mean = {k: sum(m[k] for m in cases.values()) / n for k in next(iter(cases.values()))}
    return {"per_case": cases, "mean": mean, "std": dict.fromkeys(mean, 0.0), "fps": 30.0}


KINDS = {"seed-1": "default", "seed-2": "default", "heavy-3": "heavy", "real-4": "real",
         "seed-1-both": "divergence"}


def test_means_per_kind_and_the_worst_default_case() -> None:
    row = _row({"seed-1": 4.0, "seed-2": 9.0, "heavy-3": 7.0, "real-4": 3.0})
    assert kind_means(row, KINDS) == {"default": 6.5, "heavy": 7.0, "real": 3.0,
                                      "divergence": None}
    assert worst_case(row, KINDS) == ("seed-2", 9.0)
    assert worst_case(row, KINDS, "divergence") is None


def test_divergence_ratio_pairs_each_case_with_its_twin() -> None:
    reports = {"held-out": {"methods": {"navigator": _row({"seed-1": 4.0, "seed-2": 9.0})}},
               "held-out-divergence": {"methods": {"navigator": _row({"seed-1-both": 6.0})}}}
    # only seed-1 has a divergent twin: 6 against 4
    assert divergence_ratios(reports, {"seed-1-both": "seed-1"}) == {
        "navigator": {"cases": 1, "ate_mm": 6.0, "ate_same_mm": 4.0, "ratio": 1.5}}


def test_the_summary_puts_the_held_out_set_first_and_shows_rates() -> None:
    base = _row({"seed-1": 4.0, "seed-2": 6.0})
    slow = _row({"seed-1": 6.0, "seed-2": 9.0})
    reports = {"tuning": {"methods": {"navigator": base}},
               "held-out": {"methods": {"navigator": base, "navigator/semantic-1s": slow}}}
    text = format_summary(reports, KINDS)
    assert text.index("## held-out set") < text.index("## tuning set")
    # 7.5 mm against 5.0 at the method's own rate: 1.50 times
    assert "| navigator/semantic-1s | 7.50 | 1.50 | – | – |" in text
    assert "| navigator | 5.00 ± 0.00 | 6.00 (seed-2) |" in text


def test_a_rate_with_a_part_switched_off_follows_its_rate() -> None:
    base = _row({"seed-1": 4.0})
    reports = {"held-out": {"methods": {
        "navigator": base, "navigator/semantic-1s+late-replay": _row({"seed-1": 10.0}),
        "navigator/semantic-1s": _row({"seed-1": 6.0})}}}
    text = format_summary(reports, KINDS)
    plain = text.index("| navigator/semantic-1s | 6.00 | 1.50 |")
    assert text.index("| navigator/semantic-1s+late-replay | 10.00 | 2.50 |") > plain


@pytest.mark.parametrize("coverage", [0.9])
def test_the_calibration_table_reads_the_pooled_states(coverage: float) -> None:
    row = _row({"seed-1": 4.0})
    row["pooled_by_tracking_state"] = {
        s: {"fraction": f, "trans_median_mm": e, "rot_median_deg": 5.0,
            "rot_over_90_fraction": 0.0}
        for s, f, e in (("tracking", 0.6, 1.5), ("uncertain", 0.3, 4.0), ("lost", 0.1, 12.0))}
    row["calibration"] = {"spread_coverage": coverage, "spread_median_mm": 3.0,
                          "by_confidence": [{"low": k / 10, "high": (k + 1) / 10, "frames": 1,
                                             "trans_median_mm": 1.0, "rot_median_deg": 2.0}
                                            for k in range(10)]}
    text = format_summary({"held-out": {"methods": {"navigator": row}}}, KINDS)
    assert "| navigator | 60.0 % | 1.50 | 5.0 | 0.0 % | 4.00 | 12.00 | 90.0 % | 3.00 |" in text
    assert "| 0.9–1.0 | 1 | 1.00 | 2.0 |" in text


@pytest.mark.parametrize("run", ["navigator/semantic-1s+semantic-240ms",
                                 "navigator/semantic-1s+no-such-part", "navigator/no-such"])
def test_a_variant_with_an_unknown_part_or_two_rates_is_refused(
        run: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown variant"):
        run_bench([], [run], tmp_path)
