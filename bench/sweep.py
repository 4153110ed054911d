"""One tracker setting tried on a bench case set (issue 26: settings are chosen on the
tuning set and confirmed on the held-out set, never chosen there).

    python bench/sweep.py --out out/bench --set tuning [--rate semantic-1s]
        [--method navigator] [--jobs 2] [--only CASE,...] [--baseline]
        [--start-frames 50] navigator.belief.relocalize=1e-4 [PATH=VALUE ...]

Every case of the set (bench/case_sets.py, generated once and cached under
OUT/cases/) is tracked with the settings overridden, the cases in ``--jobs``
parallel processes, with the bench's options (the paper's Powell optimizer for the
paper's methods; the navigator's own registration). A PATH is a field of
:class:`~breathvl.tracking.tracker.TrackerSettings`, dotted through its nested
settings (``navigator.belief.proposal_power``, ``navigator.max_evaluations``,
``use_motion_context``); a VALUE is JSON (``1e-4``, ``true``) of the field's type.
``--baseline`` tracks the shipped settings too, on the same cases, beside it.

Writes OUT/sweep/<method>/<label>/<set>[-<rate>]/<case>/ (poses.tum, frames.jsonl,
metrics.json) and OUT/sweep/<method>/<label>/<set>[-<rate>].json, and prints one
line per run: the mean ATE, rotation, SR-10, branch accuracy, the ATE of the first
``--start-frames`` frames of each case and of the frames after them (a change that
acts at the start should show there; on the 16 tuning cases of before 2026-12-25 a
change moved the later frames' mean by a millimetre or so by chance alone,
docs/navigator.md), the ``tracking``
frames more than 90° off and the spread's coverage (frames pooled over the cases),
and every case's ATE.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from breathvl.evaluation.bench import SEMANTIC_RATES, bench_options, semantic_rate_options
from breathvl.io.case import read_camera, read_case, read_result
from breathvl.metrics.evaluate import aggregate_metrics, trajectory_errors
from breathvl.thread_pools import limit_thread_pools
from breathvl.tracking.run import TrackOptions, track_case

sys.path.insert(0, str(Path(__file__).resolve().parent))
from case_sets import SETS, cached_case, set_cases  # noqa: E402  (a sibling script)

SUMMARY_KEYS = ("ate_trans_mm", "ate_rot_deg", "sr10", "branch_acc")
START_KEYS = ("ate_start_mm", "ate_after_start_mm")
"""Each case's mean translation error over its first ``--start-frames`` evaluated
frames, and over the frames after them (mm; None without such frames)."""
STATE_KEYS = ("tracking_frames", "tracking_over_90_frames", "spread_frames",
              "spread_covered_frames")
"""Each case's frames (from its metrics): ``tracking``, ``tracking`` more than 90° off
in rotation, with a spread, and with the error within the spread."""


def state_counts(metrics: dict[str, Any]) -> dict[str, int]:
    """:data:`STATE_KEYS` of one case's metrics (``by_tracking_state``,
    ``calibration``; 0 where a case has none)."""
    tracking = (metrics.get("by_tracking_state") or {}).get("tracking") or {}
    n = int(tracking.get("frames") or 0)
    calibration = metrics.get("calibration") or {}
    spread = int(calibration.get("frames") or 0)
    return {"tracking_frames": n,
            "tracking_over_90_frames": round(n * float(tracking.get("rot_over_90_fraction")
                                                       or 0.0)),
            "spread_frames": spread,
            "spread_covered_frames": round(spread * float(calibration.get("spread_coverage")
                                                          or 0.0))}


def start_split(errors_mm: Any, start_frames: int) -> dict[str, float | None]:
    """:data:`START_KEYS` of one case's per-frame translation errors (mm, in frame
    order, NaN where a frame has no estimate, which the means leave out)."""
    e = np.asarray(errors_mm, dtype=np.float64)
    n = max(0, int(start_frames))

    def mean(part: Any) -> float | None:
        part = part[np.isfinite(part)]
        return float(part.mean()) if part.size else None
    return {"ate_start_mm": mean(e[:n]), "ate_after_start_mm": mean(e[n:])}


def parse_override(text: str) -> tuple[str, Any]:
    """``PATH=VALUE`` as (path, value); ValueError naming what is wrong."""
    path, sep, raw = text.partition("=")
    if not sep or not re.fullmatch(r"[a-z_][a-z0-9_]*(\.[a-z_][a-z0-9_]*)*", path):
        raise ValueError(f"{text!r}: a setting is PATH=VALUE, e.g. "
                         "navigator.belief.relocalize=1e-4")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        raise ValueError(f"{text!r}: the value must be JSON (a number, true, false, "
                         "null or a quoted string)") from None
    return path, value


def with_setting(settings: Any, path: str, value: Any) -> Any:
    """``settings`` (a frozen dataclass) with the field at dotted ``path`` set to
    ``value``. ValueError for a path that names no field, or a value whose type is
    not the field's (an int is taken for a float field)."""
    head, _, rest = path.partition(".")
    known = {f.name for f in fields(settings)}
    if head not in known:
        raise ValueError(f"{type(settings).__name__} has no setting {head!r} "
                         f"(it has: {', '.join(sorted(known))})")
    current = getattr(settings, head)
    if rest:
        if not is_dataclass(current):
            raise ValueError(f"{head!r} is a value, not a group of settings: {path!r}")
        return replace(settings, **{head: with_setting(current, rest, value)})
    if is_dataclass(current):
        raise ValueError(f"{head!r} is a group of settings; name one of its fields")
    if isinstance(current, bool) != isinstance(value, bool) or (
            current is not None and not isinstance(value, type(current))
            and not (isinstance(current, float) and isinstance(value, int))):
        raise ValueError(f"{path}: expected a {type(current).__name__}, got {value!r}")
    if isinstance(current, float):
        value = float(value)
    return replace(settings, **{head: value})


def sweep_options(method: str, overrides: list[tuple[str, Any]]) -> TrackOptions:
    """The bench's options for ``method`` (:func:`~breathvl.evaluation.bench.bench_options`)
    with ``overrides`` applied to its tracker settings; ValueError for a bad one."""
    opts = bench_options()
    settings = opts.settings
    for path, value in overrides:
        settings = with_setting(settings, path, value)
    return replace(opts, method=method, settings=settings)


def _track(work: tuple[str, str, TrackOptions, str | None, int]
           ) -> tuple[str, dict[str, Any]]:
    case, out, opts, rate, start_frames = work
    if rate is not None:
        _, fps = read_camera(Path(case) / "camera.json")
        opts = semantic_rate_options(opts, rate, fps)
    summary = track_case(case, out, opts)
    m = summary.metrics or {}
    _, traj = trajectory_errors(read_case(case), read_result(out))
    return Path(case).name, {**{k: m.get(k) for k in SUMMARY_KEYS},
                             **start_split(traj.trans_errors_mm, start_frames),
                             **state_counts(m)}


def run_sweep(cases: list[Path], out: Path, opts: TrackOptions, rate: str | None,
              jobs: int, start_frames: int = 50) -> dict[str, dict[str, Any]]:
    """Every case tracked with ``opts``, ``jobs`` at a time; case -> metrics
    (:data:`SUMMARY_KEYS`, :data:`START_KEYS` and :data:`STATE_KEYS`)."""
    work = [(str(c), str(out / c.name), opts, rate, start_frames) for c in cases]
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        return dict(pool.map(_track, work))


def summary_line(label: str, per_case: dict[str, dict[str, Any]]) -> str:
    """``label``: the mean of every summary metric over the cases (the start split
    when the cases have it; the ``tracking`` frames more than 90° off and the
    spread's coverage, frames pooled over the cases, when they have them), then each
    case's ATE."""
    agg = aggregate_metrics(list(per_case.values()))

    def mean(k: str) -> float:
        m = agg.get(k, {}).get("mean")
        return float("nan") if m is None else float(m)
    cases = " ".join(f"{name}:{m['ate_trans_mm']:.2f}" for name, m in per_case.items())
    extra = ""  # the start split, then the pooled states
    if any(m.get("ate_start_mm") is not None for m in per_case.values()):
        extra = (f", start {mean('ate_start_mm'):.2f} / after it "
                 f"{mean('ate_after_start_mm'):.2f} mm")
    pooled = {k: sum(int(m.get(k) or 0) for m in per_case.values()) for k in STATE_KEYS}
    if pooled["tracking_frames"]:
        extra += (f", tracking > 90 deg off "
                  f"{100 * pooled['tracking_over_90_frames'] / pooled['tracking_frames']:.1f} %")
    if pooled["spread_frames"]:
        extra += (f", spread covers "
                  f"{100 * pooled['spread_covered_frames'] / pooled['spread_frames']:.1f} %")
    return (f"{label}: ATE {mean('ate_trans_mm'):.2f} mm, rot {mean('ate_rot_deg'):.1f} deg, "
            f"SR-10 {100 * mean('sr10'):.1f} %, branch {mean('branch_acc'):.3f}{extra} | {cases}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--set", required=True, choices=sorted(SETS))
    ap.add_argument("--rate", default=None, choices=sorted(SEMANTIC_RATES),
                    help="the semantic loop's replay rate (default: the method's own)")
    ap.add_argument("--method", default="navigator")
    ap.add_argument("--jobs", type=int, default=2, help="cases tracked in parallel")
    ap.add_argument("--only", default="", help="only these cases of the set")
    ap.add_argument("--baseline", action="store_true",
                    help="also track the shipped settings on the same cases")
    ap.add_argument("--start-frames", type=int, default=50,
                    help="the start's frames, reported apart from the rest of each case")
    ap.add_argument("settings", nargs="*", metavar="PATH=VALUE")
    args = ap.parse_args()
    limit_thread_pools()  # one BLAS and one OpenCV thread, as bench/tracking.py
    try:
        overrides = [parse_override(s) for s in args.settings]
        options = sweep_options(args.method, overrides)
    except ValueError as e:
        ap.error(str(e))
    only = {c for c in args.only.split(",") if c}
    chosen = [c for c in set_cases(args.set) if not only or c.name in only]
    if not chosen:
        ap.error(f"no case of set {args.set} is named in --only")
    cases = [cached_case(args.out, c) for c in chosen]
    runs: list[tuple[str, list[tuple[str, Any]], TrackOptions]] = []
    if args.baseline:
        runs.append(("shipped", [], sweep_options(args.method, [])))
    if overrides:
        runs.append(("+".join(args.settings), overrides, options))
    if not runs:
        ap.error("give at least one PATH=VALUE, or --baseline")
    part = args.set + (f"-{args.rate}" if args.rate else "")
    for label, ov, opts in runs:
        folder = args.out / "sweep" / args.method / re.sub(r"[^A-Za-z0-9_.=+-]", "_", label)
        per_case = run_sweep(cases, folder / part, opts, args.rate, args.jobs,
                             args.start_frames)
        (folder / f"{part}.json").write_text(json.dumps(
            {"method": args.method, "set": args.set, "rate": args.rate,
             "settings": dict(ov), "per_case": per_case}, indent=2) + "\n")
        print(summary_line(f"{args.method} {part} {label}", per_case), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
