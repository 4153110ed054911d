"""The benchmark: every method on every case, in the layout of the paper's tables.

``OUT/bench.json``::

    {"machine": {...},
     "methods": {M: {"per_case": {CASE: METRICS}, "mean": METRICS, "std": METRICS,
                     "timing_ms": {"perception": {"p50", "p95"}, "registration": {...},
                                   "semantic": {...}, "frame": {...}},
                     "fps": float}}}

METRICS has the keys of ``metrics.json``. For a method that estimates its tracking
state, each case's METRICS also has ``by_tracking_state`` (as in ``metrics.json``)
and the method has ``"by_tracking_state": {STATE: {"frames": total over cases,
"fraction", "trans_mean_mm", "trans_median_mm": means over the cases (those with
frames in that state for the errors)}}``. ``fps`` is frames tracked per second of
wall time over all cases (the semantic backend included, since replay runs it
in line). Variants are a method with one part switched off (:data:`ABLATIONS`):
``semantic-only/no-context`` is ``semantic-only`` with the motion context switched
off (the ablation of the paper's Table 4); ``navigator/<part>`` is the shipped
tracker with one of its parts off, one row each.
``OUT/bench.md`` holds the same numbers as Markdown tables; tracked results are
kept in ``OUT/results/<method>/<case>/``.
"""

from __future__ import annotations

import json
import math
import os
import platform
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from breathvl.io.case import TRACKING_STATES, read_camera, read_case, read_result
from breathvl.metrics.evaluate import (
    METRIC_KEYS,
    FrameQuality,
    aggregate_metrics,
    errors_by_tracking_state,
    frame_quality,
    spread_calibration,
)
from breathvl.metrics.summary import summarize_values
from breathvl.registration.cost import CostWeights
from breathvl.registration.options import RegistrationOptions
from breathvl.tracking.orientation_anchor import AnchorSettings
from breathvl.tracking.run import TrackOptions, track_case
from breathvl.tracking.schedule import frames_spanned
from breathvl.tracking.tracker import TrackerSettings

NO_CONTEXT = "/no-context"
STAGES = ("perception", "registration", "semantic", "frame")


def bench_options() -> TrackOptions:
    """The options every bench row starts from (``bench/tracking.py``,
    ``bench/sweep.py``): the paper's Powell optimizer for the paper's methods; the
    navigator registers with its own."""
    return TrackOptions(settings=TrackerSettings(registration=RegistrationOptions(
        optimizer="powell")))


def _navigator(opts: TrackOptions, **changes: Any) -> TrackOptions:
    nav = replace(opts.settings.navigator, **changes)
    return replace(opts, settings=replace(opts.settings, navigator=nav))


ABLATIONS: dict[str, Callable[[TrackOptions], TrackOptions]] = {
    "no-context": lambda o: replace(o, settings=replace(o.settings, use_motion_context=False)),
    "no-belief": lambda o: _navigator(o, use_belief=False),
    "several-hypotheses": lambda o: _navigator(o, hypotheses=3, refine=2, belief_places=12),
    "paper-cost": lambda o: _navigator(o, weights=CostWeights()),
    "lumen-roll": lambda o: _navigator(o, lumen_roll=True),
    "no-frame-motion": lambda o: _navigator(o, frame_motion=False),
    "no-roll-belief": lambda o: _navigator(o, roll_belief=False, inject_rolls_found=8),
    "no-anchor": lambda o: _navigator(o, anchor=AnchorSettings(weight=0.0)),
    "late-replay": lambda o: _navigator(o, belief=replace(o.settings.navigator.belief,
                                                          max_lag_frames=45)),
    "refine-prior": lambda o: _navigator(o, refine_prior=True, refine_position_weight=2e-4),
    "area-sampling": lambda o: _navigator(o, depth_sampling="area"),
    "dead-reckoning": lambda o: _navigator(o, dead_reckon_cost=0.1),
    "no-challengers": lambda o: _navigator(o, challengers=0),
    "before-issue-26": lambda o: _navigator(o, frame_motion=False, roll_belief=False,
                                            inject_rolls_found=8, spread_mass=0.0,
                                            anchor=AnchorSettings(weight=0.0),
                                            depth_sampling="area"),
}
"""``variant -> options with that part off``: ``no-context`` (the backend gets no
motion context), ``no-belief`` (part 1: no place belief; proposals re-inject at
their own branch), ``several-hypotheses`` (part 2 with three hypotheses kept, two refined and the
belief's 12 strongest places costed every frame: the shipped settings keep one),
``paper-cost`` (part 4: the paper's FAM weights instead of the navigator's cost),
``lumen-roll`` (part 3, roll from the lumens, switched *on*: it is off in the
shipped settings because it made the rotation worse), ``no-frame-motion`` (part 6:
no motion read from the frames), ``no-roll-belief`` (part 7: the roll is the
cheapest candidate's, re-injected places at 8 rolls), ``no-anchor`` (part 9: no
orientation carried by the frame motion through untrusted frames), ``late-replay`` (switched
*on*: a proposal 3 to 45 frames late is applied at its own frame and the frames
since replayed, ``belief.max_lag_frames`` 45; it matters with a slow semantic
rate, ``navigator/semantic-1s+late-replay``; off in the shipped settings because
the tuning set did not confirm it), ``refine-prior`` (switched *on*: the
refinement minimizes the cost plus the rotation priors and 2e-4 per mm² from the
predicted position, ``NavigatorSettings.refine_prior``; off in the shipped settings
because the held-out set did not confirm it), ``area-sampling`` (the frame's depth
averaged over each grid cell, as the paper's methods do, instead of sampled at the
renderer's rays, ``NavigatorSettings.depth_sampling``), ``dead-reckoning`` (switched
*on*: a frame that no candidate explains, refined cost above 0.1, reports the frame
motion's prediction instead of the refined candidate,
``NavigatorSettings.dead_reckon_cost``; off in the shipped settings because the
tuning set's neighbouring thresholds did not confirm it), ``no-challengers`` (part 10
off: no candidate kept beside the reported pose, ``NavigatorSettings.challengers``
0), ``before-issue-26`` (parts
6, 7 and 9 off, the spread of the hypotheses and the area sampling: the navigator as
it was; the challengers stay). A variant may join
parts with ``+``, at most one of them a :data:`SEMANTIC_RATES` rate."""

NAVIGATOR_ABLATIONS = ("no-challengers", "no-frame-motion", "no-roll-belief", "no-anchor",
                       "area-sampling", "before-issue-26",
                       "no-belief", "several-hypotheses", "lumen-roll", "paper-cost",
                       "no-context")
"""The rows ``run_bench`` adds after ``navigator``, one per part switched off."""

SEMANTIC_RATES: dict[str, tuple[float, float]] = {
    "semantic-240ms": (0.24, 0.24),
    "semantic-1s": (1.0, 1.0),
    "semantic-first-only": (math.inf, 0.24),
}
"""``variant -> (interval_s, latency_s)`` of the semantic loop in replay, for any
method (``breath-vl/semantic-1s``): the paper's VLM (a proposal every 240 ms, 240 ms
late), a slow one (every second, a second late), and none after the first (which
arrives 240 ms late). Without a variant a method runs at its own rate
(``Method.semantic_interval_s``)."""


def semantic_rate_options(opts: TrackOptions, variant: str, fps: float) -> TrackOptions:
    """``opts`` with the replay schedule of :data:`SEMANTIC_RATES` ``[variant]`` at
    ``fps`` (in frames: every ``ceil(interval · fps)``, ``ceil(latency · fps)`` late;
    an infinite interval asks on the first frame only)."""
    interval_s, latency_s = SEMANTIC_RATES[variant]
    every = 2**31 - 1 if math.isinf(interval_s) else frames_spanned(interval_s, fps)
    return replace(opts, every=every, delay=frames_spanned(latency_s, fps))

def _machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


def _stage_values(result_dir: Path) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {s: [] for s in STAGES}
    with open(result_dir / "frames.jsonl") as f:
        for line in f:
            rec = json.loads(line)
            for k, v in (rec.get("timing_ms") or {}).items():
                if k in out:
                    out[k].append(float(v))
    return out


def run_parts(run: str) -> tuple[str, list[str], str | None]:
    """A bench row's name ``method[/part+part...]`` as (method, its :data:`ABLATIONS`
    in order, its :data:`SEMANTIC_RATES` rate or None). ValueError for an unknown
    part or more than one rate."""
    method, _, variant = run.partition("/")
    parts = variant.split("+") if variant else []
    unknown = [p for p in parts if p not in ABLATIONS and p not in SEMANTIC_RATES]
    rates = [p for p in parts if p in SEMANTIC_RATES]
    if unknown or len(rates) > 1:
        raise ValueError(f"unknown variant {variant!r} in {run!r} (parts joined by '+', "
                         f"at most one rate); known: "
                         f"{', '.join([*ABLATIONS, *SEMANTIC_RATES])}")
    return method, [p for p in parts if p in ABLATIONS], rates[0] if rates else None


def _bench_run(work: tuple[str, list[str], str, TrackOptions, bool]) -> dict[str, Any]:
    """One row of the bench: ``run`` (a method or ``method/variant``) on every case."""
    run, case_dirs, out_dir, base, progress = work
    out = Path(out_dir)
    method, ablations, rate = run_parts(run)
    opts = replace(base, method=method)
    for part in ablations:
        opts = ABLATIONS[part](opts)
    per_case: dict[str, Any] = {}
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    pooled: list[FrameQuality] = []
    frames, wall = 0, 0.0
    for case in case_dirs:
        name = Path(case).name
        res_dir = out / "results" / run.replace("/", "_") / name
        case_opts = opts
        if rate is not None:
            _, fps = read_camera(Path(case) / "camera.json")
            case_opts = semantic_rate_options(opts, rate, fps)
        summary = track_case(case, res_dir, case_opts, progress=progress)
        m = summary.metrics or {}
        per_case[name] = {k: m.get(k) for k in METRIC_KEYS}
        for extra in ("by_tracking_state", "calibration"):
            if m.get(extra) is not None:
                per_case[name][extra] = m[extra]
        if m:
            pooled.append(frame_quality(read_case(case), read_result(res_dir)))
        for k, v in _stage_values(res_dir).items():
            stages[k].extend(v)
        frames += summary.frames
        wall += summary.wall_s
    agg = aggregate_metrics(list(per_case.values()))
    row: dict[str, Any] = {
        "per_case": per_case,
        "mean": {k: agg[k]["mean"] if k in agg else None for k in METRIC_KEYS},
        "std": {k: agg[k]["std"] if k in agg else None for k in METRIC_KEYS},
        "timing_ms": {s: summarize_values(v) for s, v in stages.items()},
        "fps": frames / wall if wall > 0 else None,
    }
    by_state = tracking_state_summary(list(per_case.values()))
    if by_state is not None:
        row["by_tracking_state"] = by_state
    if pooled:
        states = [s for q in pooled for s in q.states]
        trans = np.concatenate([q.trans_errors_mm for q in pooled])
        rot = np.concatenate([q.rot_errors_deg for q in pooled])
        pooled_states = errors_by_tracking_state(states, trans, rot)
        if pooled_states is not None:
            row["pooled_by_tracking_state"] = pooled_states
        calibration = spread_calibration([v for q in pooled for v in q.spreads_mm],
                                         [v for q in pooled for v in q.confidences], trans, rot)
        if calibration is not None:
            row["calibration"] = calibration
    return row


def run_bench(case_dirs: Sequence[str | Path], methods: Sequence[str], out_dir: str | Path,
              options: TrackOptions | None = None, ablate_context: bool = True,
              progress: bool = False, jobs: int = 1,
              semantic_rates: bool = False) -> dict[str, Any]:
    """Track every case with every method, evaluate, write bench.json and bench.md.

    Args:
        case_dirs: case folders with ground truth.
        methods: method names, or ``method/variant`` (:data:`ABLATIONS`); with
            ``ablate_context``, ``semantic-only/no-context`` follows
            ``semantic-only`` and the :data:`NAVIGATOR_ABLATIONS` follow
            ``navigator``.
        options: common tracking options (the method is replaced per run).
        semantic_rates: add a row per :data:`SEMANTIC_RATES` after ``navigator``
            (``method/semantic-1s`` in ``methods`` runs any method at that rate).
        jobs: rows tracked in parallel processes (the timings and ``fps`` of rows
            that ran side by side share the machine's cores: measure speed with 1).
    """
    base = options or TrackOptions()
    out = Path(out_dir)
    runs = list(methods)
    if ablate_context and "semantic-only" in runs:
        runs.insert(runs.index("semantic-only") + 1, "semantic-only" + NO_CONTEXT)
    if ablate_context and "navigator" in runs:
        at = runs.index("navigator") + 1
        runs[at:at] = [f"navigator/{a}" for a in NAVIGATOR_ABLATIONS
                       if f"navigator/{a}" not in runs]
    if semantic_rates and "navigator" in runs:
        at = runs.index("navigator") + 1
        rates = [*SEMANTIC_RATES, "semantic-1s+late-replay"]
        runs[at:at] = [f"navigator/{a}" for a in rates if f"navigator/{a}" not in runs]
    for run in runs:
        run_parts(run)  # refuses an unknown variant before anything is tracked
    report: dict[str, Any] = {"machine": _machine(), "cases": [str(c) for c in case_dirs],
                              "methods": {}}
    work = [(run, [str(c) for c in case_dirs], str(out), base, progress) for run in runs]
    if jobs > 1 and len(work) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs) as pool:
            rows = list(pool.map(_bench_run, work))
    else:
        rows = [_bench_run(w) for w in work]
    for run, row in zip(runs, rows, strict=True):
        report["methods"][run] = row
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    (out / "bench.md").write_text(format_bench(report))
    return report


def tracking_state_summary(per_case: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """Over cases, per tracking state: the frames in it (summed) and the means of the
    cases' fraction of frames and mean / median translation error (a case without
    frames in a state is left out of that state's errors); None when no case has
    ``by_tracking_state``."""
    cases = [m["by_tracking_state"] for m in per_case if m.get("by_tracking_state")]
    if not cases:
        return None
    out: dict[str, Any] = {}
    for state in TRACKING_STATES:
        rows = [c[state] for c in cases if state in c]
        agg = aggregate_metrics(rows)
        out[state] = {"frames": int(sum(r.get("frames") or 0 for r in rows)),
                      **{k: agg[k]["mean"] if k in agg else None
                         for k in ("fraction", "trans_mean_mm", "trans_median_mm")}}
    return out


_COLUMNS = (("ate_trans_mm", "ATE trans (mm)", 1.0, 2), ("ate_rot_deg", "ATE rot (deg)", 1.0, 1),
            ("sr5", "SR-5 (%)", 100.0, 1), ("sr10", "SR-10 (%)", 100.0, 1),
            ("branch_acc", "branch acc", 1.0, 3), ("branch_f1", "branch F1", 1.0, 3),
            ("depth_mae", "depth MAE", 1.0, 3), ("depth_rmse", "depth RMSE", 1.0, 3),
            ("lmk_f1_0.1", "lmk F1@0.1", 1.0, 3), ("lmk_f1_1", "lmk F1@1", 1.0, 3))


def _fmt(v: Any, scale: float, digits: int) -> str:
    return "–" if v is None else f"{v * scale:.{digits}f}"


def format_bench(report: dict[str, Any]) -> str:
    """bench.json as Markdown: mean ± std per method, per-case tables, timing."""
    lines = ["# Benchmark", ""]
    mach = report.get("machine", {})
    lines += [f"Machine: {mach.get('platform')}, {mach.get('cpus')} CPUs, Python "
              f"{mach.get('python')}. Cases: {', '.join(Path(c).name for c in report['cases'])}.",
              "", "## Mean ± std over cases", ""]
    head = "| method | " + " | ".join(c[1] for c in _COLUMNS) + " |"
    lines += [head, "|" + "---|" * (len(_COLUMNS) + 1)]
    for run, r in report["methods"].items():
        cells = [f"{_fmt(r['mean'].get(k), s, d)} ± {_fmt(r['std'].get(k), s, d)}"
                 for k, _, s, d in _COLUMNS]
        lines.append(f"| {run} | " + " | ".join(cells) + " |")
    lines += ["", "## Timing per frame (ms, p50 / p95) and throughput", "",
              "| method | perception | registration | semantic | frame | fps |",
              "|---|---|---|---|---|---|"]
    for run, r in report["methods"].items():
        t = r["timing_ms"]
        cells = [f"{_fmt(t[s]['p50'], 1, 1)} / {_fmt(t[s]['p95'], 1, 1)}" for s in STAGES]
        lines.append(f"| {run} | " + " | ".join(cells) + f" | {_fmt(r['fps'], 1, 1)} |")
    with_states = {run: r["by_tracking_state"] for run, r in report["methods"].items()
                   if r.get("by_tracking_state")}
    if with_states:
        lines += ["", "## Error per tracking state (methods that estimate it)", "",
                  "Fraction of frames in each state and their mean translation error (mm), "
                  "means over cases.", "",
                  "| method | " + " | ".join(f"{s} (% frames) | {s} error (mm)"
                                             for s in TRACKING_STATES) + " |",
                  "|" + "---|" * (2 * len(TRACKING_STATES) + 1)]
        for run, by_state in with_states.items():
            cells = []
            for state in TRACKING_STATES:
                v = by_state.get(state, {})
                cells += [_fmt(v.get("fraction"), 100.0, 1), _fmt(v.get("trans_mean_mm"), 1.0, 2)]
            lines.append(f"| {run} | " + " | ".join(cells) + " |")
    lines += ["", "## Per case", ""]
    for run, r in report["methods"].items():
        lines += [f"### {run}", "", "| case | " + " | ".join(c[1] for c in _COLUMNS) + " |",
                  "|" + "---|" * (len(_COLUMNS) + 1)]
        for case, m in r["per_case"].items():
            lines.append(f"| {case} | " + " | ".join(_fmt(m.get(k), s, d)
                                                     for k, _, s, d in _COLUMNS) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"
