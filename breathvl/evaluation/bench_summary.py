"""The bench's headline: the held-out set first, the tuning set beside it.

:func:`format_summary` reads the reports that :func:`~breathvl.evaluation.bench.run_bench`
wrote for each case set (``{set name: bench.json}``) and the kind of every case
(``default``, ``heavy`` or ``real``: the row groups of issue 26's targets) and writes
one Markdown page: accuracy per method and set, each case kind on its own, the
semantic-rate rows against the method's own rate, and how well the tracker's
``tracking_state``, ``confidence`` and ``position_spread_mm`` describe its error.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from breathvl.evaluation.bench import SEMANTIC_RATES, run_parts

KINDS = ("default", "heavy", "real", "divergence")


def _f(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    return "–" if v is None else f"{v * scale:.{digits}f}"


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def kind_means(row: Mapping[str, Any], kinds: Mapping[str, str], key: str = "ate_trans_mm"
               ) -> dict[str, float | None]:
    """``kind -> mean of key`` over the row's cases of that kind (None without any)."""
    out: dict[str, float | None] = {}
    for kind in KINDS:
        vals = [m[key] for case, m in row["per_case"].items()
                if kinds.get(case) == kind and m.get(key) is not None]
        out[kind] = _mean(vals)
    return out


def worst_case(row: Mapping[str, Any], kinds: Mapping[str, str], kind: str = "default"
               ) -> tuple[str, float] | None:
    """The case of ``kind`` with the largest ATE, and that ATE (mm)."""
    vals = [(case, m["ate_trans_mm"]) for case, m in row["per_case"].items()
            if kinds.get(case) == kind and m.get("ate_trans_mm") is not None]
    return max(vals, key=lambda cv: cv[1]) if vals else None


def _accuracy_table(report: Mapping[str, Any], kinds: Mapping[str, str]) -> list[str]:
    lines = ["| method | ATE (mm) | worst default case (mm) | rot (°) | SR-5 | SR-10 | "
             "branch acc | " + " | ".join(f"{k} ATE" for k in KINDS) + " | fps |",
             "|---|---|---|---|---|---|---|" + "---|" * len(KINDS) + "---|"]
    for run, r in report["methods"].items():
        m, sd = r["mean"], r["std"]
        by_kind = kind_means(r, kinds)
        worst = worst_case(r, kinds)
        lines.append(
            f"| {run} | {_f(m.get('ate_trans_mm'))} ± {_f(sd.get('ate_trans_mm'))} | "
            + (f"{worst[1]:.2f} ({worst[0]})" if worst else "–")
            + f" | {_f(m.get('ate_rot_deg'), digits=1)} | {_f(m.get('sr5'), 100, 1)} % | "
            f"{_f(m.get('sr10'), 100, 1)} % | {_f(m.get('branch_acc'), digits=3)} | "
            + " | ".join(_f(by_kind[k]) for k in KINDS) + f" | {_f(r.get('fps'), digits=1)} |")
    return lines


def _rate_table(reports: Mapping[str, Mapping[str, Any]]) -> list[str]:
    names = list(reports)
    rows: list[str] = []
    base_runs = {run for rep in reports.values() for run in rep["methods"]
                 if "/" not in run}
    parsed = {run: run_parts(run) for rep in reports.values() for run in rep["methods"]}
    for base in sorted(base_runs):
        # each rate, alone first, then joined to other parts (``semantic-1s+late-replay``)
        at_rates = [run for rate in SEMANTIC_RATES for run in sorted(
            (r for r, (m, parts, at) in parsed.items() if m == base and at == rate),
            key=lambda r: len(parsed[r][1]))]
        for run in at_rates:
            cells = []
            for name in names:
                methods = reports[name]["methods"]
                ate = methods.get(run, {}).get("mean", {}).get("ate_trans_mm")
                ref = methods.get(base, {}).get("mean", {}).get("ate_trans_mm")
                ratio = ate / ref if ate is not None and ref else None
                cells += [_f(ate), _f(ratio)]
            rows.append(f"| {run} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    head = "| row | " + " | ".join(f"{n}: ATE (mm) | {n}: × own rate" for n in names) + " |"
    return [head, "|---|" + "---|" * (2 * len(names)), *rows]


def _calibration_table(report: Mapping[str, Any]) -> list[str]:
    lines = ["| method | `tracking` frames | `tracking` median (mm) | `tracking` median (°) | "
             "`tracking` > 90° off | `uncertain` median (mm) | `lost` median (mm) | "
             "spread covers error | spread median (mm) |",
             "|---|---|---|---|---|---|---|---|---|"]
    any_row = False
    for run, r in report["methods"].items():
        st = r.get("pooled_by_tracking_state")
        cal = r.get("calibration")
        if st is None:
            continue
        any_row = True
        tr = st["tracking"]
        lines.append(
            f"| {run} | {_f(tr['fraction'], 100, 1)} % | {_f(tr['trans_median_mm'])} | "
            f"{_f(tr.get('rot_median_deg'), digits=1)} | "
            f"{_f(tr.get('rot_over_90_fraction'), 100, 1)} % | "
            f"{_f(st['uncertain']['trans_median_mm'])} | {_f(st['lost']['trans_median_mm'])} | "
            + (f"{_f(cal['spread_coverage'], 100, 1)} % | {_f(cal['spread_median_mm'])} |"
               if cal else "– | – |"))
    return lines if any_row else []


def _decile_table(report: Mapping[str, Any], run: str) -> list[str]:
    cal = report["methods"].get(run, {}).get("calibration")
    if not cal:
        return []
    lines = [f"Error per confidence decile, `{run}` (frames pooled over the set's cases):", "",
             "| confidence | frames | median error (mm) | median rotation error (°) |",
             "|---|---|---|---|"]
    for b in cal["by_confidence"]:
        lines.append(f"| {b['low']:.1f}–{b['high']:.1f} | {b['frames']} | "
                     f"{_f(b['trans_median_mm'])} | {_f(b['rot_median_deg'], digits=1)} |")
    return lines


def divergence_ratios(reports: Mapping[str, Mapping[str, Any]], pairs: Mapping[str, str]
                      ) -> dict[str, dict[str, Any]]:
    """``method -> {"cases", "ate_mm", "ate_same_mm", "ratio"}``: each divergent case's
    ATE against the same case's without divergence (``pairs``: divergent case ->
    that case), mean over the pairs both of which the method tracked; ``ratio`` is
    the ratio of the means."""
    per_case: dict[str, dict[str, float]] = {}
    for rep in reports.values():
        for run, row in rep["methods"].items():
            for case, m in row["per_case"].items():
                if m.get("ate_trans_mm") is not None:
                    per_case.setdefault(run, {})[case] = m["ate_trans_mm"]
    out: dict[str, dict[str, Any]] = {}
    for run, ates in per_case.items():
        both = [(ates[d], ates[c]) for d, c in pairs.items() if d in ates and c in ates]
        if not both:
            continue
        a, b = float(np.mean([x for x, _ in both])), float(np.mean([y for _, y in both]))
        out[run] = {"cases": len(both), "ate_mm": a, "ate_same_mm": b,
                    "ratio": a / b if b > 0 else None}
    return out


def format_summary(reports: Mapping[str, Mapping[str, Any]], kinds: Mapping[str, str],
                   pairs: Mapping[str, str] | None = None, headline: str = "held-out") -> str:
    """The bench's summary page (Markdown) from ``{set: bench.json}``, ``{case name:
    kind}`` and the divergence ``pairs`` (:func:`divergence_ratios`); the
    ``headline`` set comes first."""
    order = sorted(reports, key=lambda n: (n != headline, n.endswith("-divergence"), n))
    lines = ["# Tracking bench: held-out and tuning sets", "",
             "Settings are chosen on the tuning set only; the held-out set is the headline.",
             ""]
    for name in order:
        rep = reports[name]
        cases = list(next(iter(rep["methods"].values()))["per_case"]) if rep["methods"] else []
        counts = ", ".join(f"{sum(kinds.get(c) == k for c in cases)} {k}" for k in KINDS)
        lines += [f"## {name} set ({len(cases)} cases: {counts})", "",
                  *_accuracy_table(rep, kinds), ""]
    rates = _rate_table({n: reports[n] for n in order})
    if rates:
        lines += ["## Semantic rate", "",
                  "Each row against the same method at its own rate, mean ATE over the set.",
                  "", *rates, ""]
    for name in [n for n in order if n.endswith("-divergence")]:
        base = name.removesuffix("-divergence")
        ratios = divergence_ratios({n: reports[n] for n in (name, base) if n in reports},
                                   pairs or {})
        if ratios:
            lines += [f"## CT-to-body divergence, {base} set", "",
                      "Each case rendered through a body that differs from the map "
                      "(`--divergence both`) against the same case without.", "",
                      "| method | cases | ATE with (mm) | ATE without (mm) | × |",
                      "|---|---|---|---|---|",
                      *[f"| {run} | {r['cases']} | {_f(r['ate_mm'])} | {_f(r['ate_same_mm'])} | "
                        f"{_f(r['ratio'])} |" for run, r in ratios.items()], ""]
    for name in order:
        cal = _calibration_table(reports[name])
        if cal:
            lines += [f"## Tracking state and spread, {name} set", "",
                      "Frames pooled over the set's cases.", "", *cal, "",
                      *_decile_table(reports[name], "navigator"), ""]
    return "\n".join(lines) + "\n"
