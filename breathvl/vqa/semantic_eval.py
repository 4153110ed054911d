"""The semantic module alone: a backend over labelled frames, with and without the
motion context (the paper's Tables 3 and 4).

Every selected labelled frame (:func:`breathvl.vqa.frames.select_frames`) is proposed
twice: with the ground-truth motion context (the construction the VQA data uses) and
with none (``context=None``). The metrics are those of SPEC.md and are computed by
:mod:`breathvl.metrics.branch_metrics` and :mod:`breathvl.metrics.landmark_metrics`
with the conventions of :func:`breathvl.metrics.evaluate.evaluate`:

* a rejected proposal has no branch: a wrong branch, no depth, no landmarks (the
  frame's ground-truth landmarks are misses);
* a labelled frame whose ground-truth branch is null is left out of the branch and
  depth metrics (not of the landmark metric);
* insertion-depth MAE / RMSE only over frames whose branch is right;
* landmark F1@β: one-to-one matching by name, a hit within β·min(H, W) frame pixels.

``OUT/semantic.json``::

    {"with_motion_context": METRICS, "without_motion_context": METRICS,
     "backend": NAME, "options": {...}, "cases": [...], "every": K, "frames_limit": N,
     "wall_s": float}

METRICS holds ``branch_acc``, ``branch_precision``, ``branch_recall``, ``branch_f1``,
``depth_mae``, ``depth_rmse``, ``lmk_f1_0.1``, ``lmk_f1_1`` (each the mean over cases
of the per-case value, SPEC.md; null when no case defines it) and ``frames`` (frames
evaluated, all cases), plus ``std`` (std over cases, population), ``pooled`` (the
same metrics over all frames of all cases at once), ``per_case`` ({case: per-case
METRICS}), ``rejected`` (rejected proposals) and ``rejected_reasons``
({reason: count}), ``latency_ms`` ({p50, p95} of the backend's wall time per call).
``OUT/semantic.md`` holds the table; ``OUT/predictions.jsonl`` one line per frame
with the ground truth and both proposals.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from breathvl.airway.io import load_case_map
from breathvl.errors import InvalidCase, UnknownBackend
from breathvl.io.case import Case, FrameLabel, read_case
from breathvl.metrics.branch_metrics import branch_metrics, depth_errors
from breathvl.metrics.evaluate import aggregate_metrics, write_metrics
from breathvl.metrics.landmark_metrics import (
    Landmark,
    LandmarkCounts,
    landmark_f1,
    landmark_threshold_px,
)
from breathvl.metrics.summary import summarize_values
from breathvl.semantic.backend import backend_names, make_backend
from breathvl.semantic.proposal import SemanticProposal
from breathvl.vqa.frames import LabelledFrame, iter_selected, select_frames

WITH, WITHOUT = "with_motion_context", "without_motion_context"
MODES = (WITH, WITHOUT)
METRIC_KEYS = ("branch_acc", "branch_precision", "branch_recall", "branch_f1", "depth_mae",
               "depth_rmse", "lmk_f1_0.1", "lmk_f1_1")
SEMANTIC_KEYS = (*METRIC_KEYS, "frames")
"""The keys every METRICS dict of semantic.json has."""


@dataclass(frozen=True)
class CaseFrames:
    """The ground truth and the proposals of one case's evaluated frames.

    Attributes:
        labels: the frames' ground truth.
        proposals: one proposal per label, same order.
        width, height: the case's frame size, px (the landmark hit radius).
    """

    labels: Sequence[FrameLabel]
    proposals: Sequence[SemanticProposal]
    width: int
    height: int


def _clean(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def _landmarks(lms: Sequence[Any]) -> list[Landmark]:
    return [(lm.name, float(lm.x), float(lm.y)) for lm in lms]


def semantic_metrics(groups: Sequence[CaseFrames]) -> dict[str, Any]:
    """The semantic metrics over all frames of ``groups`` together (one group: one
    case; several: pooled), conventions in the module docstring.

    Returns:
        {``branch_acc`` ... ``lmk_f1_1``: float or None, ``frames``: int,
        ``branch_frames``, ``depth_frames``: int, ``rejected``: int,
        ``lmk_counts_0.1``, ``lmk_counts_1``: {tp, fp, fn}}.
    """
    gt_branch: list[str] = []
    gt_depth: list[float | None] = []
    pred_branch: list[str | None] = []
    pred_depth: list[float | None] = []
    counts = {0.1: LandmarkCounts(), 1.0: LandmarkCounts()}
    frames = rejected = 0
    for g in groups:
        if len(g.labels) != len(g.proposals):
            raise ValueError(f"{len(g.labels)} labels for {len(g.proposals)} proposals")
        for lab, prop in zip(g.labels, g.proposals, strict=True):
            frames += 1
            rejected += prop.rejected is not None
            if lab.branch is not None:
                gt_branch.append(lab.branch)
                gt_depth.append(lab.insertion_depth)
                pred_branch.append(prop.branch)
                pred_depth.append(None if prop.branch is None else prop.insertion_depth)
        pairs = [(_landmarks(lab.landmarks), _landmarks(prop.landmarks))
                 for lab, prop in zip(g.labels, g.proposals, strict=True)]
        for beta in counts:
            _, c = landmark_f1(pairs, landmark_threshold_px(beta, g.width, g.height))
            counts[beta] = counts[beta] + c
    br = branch_metrics(gt_branch, pred_branch)
    mae, rmse, n_depth = depth_errors(gt_branch, gt_depth, pred_branch, pred_depth)
    return {
        "branch_acc": _clean(br.accuracy), "branch_precision": _clean(br.precision),
        "branch_recall": _clean(br.recall), "branch_f1": _clean(br.f1),
        "depth_mae": _clean(mae), "depth_rmse": _clean(rmse),
        "lmk_f1_0.1": counts[0.1].f1 if frames else None,
        "lmk_f1_1": counts[1.0].f1 if frames else None,
        "frames": frames, "branch_frames": br.frames, "depth_frames": n_depth,
        "rejected": rejected,
        "lmk_counts_0.1": {"tp": counts[0.1].tp, "fp": counts[0.1].fp, "fn": counts[0.1].fn},
        "lmk_counts_1": {"tp": counts[1.0].tp, "fp": counts[1.0].fp, "fn": counts[1.0].fn},
    }


def summarize(per_case: Mapping[str, CaseFrames], latency_ms: Sequence[float] = ()
              ) -> dict[str, Any]:
    """METRICS of one mode (module docstring) from each case's frames."""
    cases = {name: semantic_metrics([g]) for name, g in per_case.items()}
    agg = aggregate_metrics([{k: m[k] for k in METRIC_KEYS} for m in cases.values()])
    reasons = Counter(p.rejected for g in per_case.values() for p in g.proposals
                      if p.rejected is not None)
    return {
        **{k: agg[k]["mean"] if k in agg else None for k in METRIC_KEYS},
        "frames": sum(m["frames"] for m in cases.values()),
        "rejected": sum(m["rejected"] for m in cases.values()),
        "rejected_reasons": dict(sorted(reasons.items())),
        "std": {k: agg[k]["std"] if k in agg else None for k in METRIC_KEYS},
        "pooled": semantic_metrics(list(per_case.values())),
        "per_case": cases,
        "latency_ms": summarize_values(latency_ms),
    }


def _check_backend(name: str) -> None:
    if name not in backend_names():
        raise UnknownBackend(f"unknown semantic backend {name!r}; known backends: "
                             f"{', '.join(backend_names())}")


def _close(backend: Any) -> None:
    close = getattr(backend, "close", None)
    if callable(close):
        close()


def evaluate_backend(case_dirs: Sequence[str | Path], backend: str, out_dir: str | Path,
                     options: Mapping[str, Any] | None = None, every: int = 1,
                     frames: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Run ``backend`` over the labelled frames of ``case_dirs`` with and without the
    motion context; write semantic.json, semantic.md, predictions.jsonl into
    ``out_dir``.

    Args:
        backend: a name :func:`breathvl.semantic.backend.make_backend` knows; it is
            built once per case (its map and the case's camera).
        options: passed to the backend's factory as keyword arguments.
        every: every ``every``-th labelled frame of each case.
        frames: at most this many (selected) frames per case.
    Returns:
        The content of semantic.json.
    Raises:
        UnknownBackend, BackendUnavailable: from the backend registry (before any
            case is read for UnknownBackend; at the first case for the other).
        InvalidCase: a folder that is not a case, a case without labelled frames.
    """
    _check_backend(backend)
    opts = dict(options or {})
    cases: list[Case] = [read_case(d) for d in case_dirs]
    names = [c.path.resolve().name for c in cases]
    if len(set(names)) != len(names):
        raise InvalidCase("case folder names must be distinct (they name the per-case "
                          f"results): {', '.join(names)}")
    selected = {n: select_frames(c, every, frames) for n, c in zip(names, cases, strict=True)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    results: dict[str, dict[str, CaseFrames]] = {m: {} for m in MODES}
    latency: dict[str, list[float]] = {m: [] for m in MODES}
    bar: Any = None
    try:
        with open(out / "predictions.jsonl", "w") as pred_file:
            for name, case in zip(names, cases, strict=True):
                model = make_backend(backend, load_case_map(case), case.intrinsics, **opts)
                if progress and bar is None:
                    # only once a backend is built: its errors are not mixed with a bar
                    from breathvl.progress import progress_bar

                    bar = progress_bar(desc=f"vqa eval {backend}", unit="frame",
                                       total=sum(map(len, selected.values())))
                props: dict[str, list[SemanticProposal]] = {m: [] for m in MODES}
                done: list[LabelledFrame] = []
                try:
                    for frame, image in iter_selected(case, selected[name]):
                        for mode in MODES:
                            ctx = frame.context if mode == WITH else None
                            t = time.perf_counter()
                            p = model.propose(image, frame.index, ctx)
                            latency[mode].append((time.perf_counter() - t) * 1e3)
                            props[mode].append(p)
                        done.append(frame)
                        pred_file.write(json.dumps({
                            "case": name, "frame": frame.index,
                            "gt": {"branch": frame.label.branch,
                                   "insertion_depth": frame.label.insertion_depth,
                                   "landmarks": [lm.model_dump() for lm in frame.label.landmarks]},
                            "motion_context": list(frame.context.branches),
                            WITH: props[WITH][-1].to_dict(),
                            WITHOUT: props[WITHOUT][-1].to_dict()}) + "\n")
                        if bar is not None:
                            bar.update(1)
                finally:
                    _close(model)
                w, h = case.intrinsics.width, case.intrinsics.height
                for mode in MODES:
                    results[mode][name] = CaseFrames([f.label for f in done], props[mode], w, h)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0

    report: dict[str, Any] = {m: summarize(results[m], latency[m]) for m in MODES}
    report.update({
        "backend": backend,
        "options": {k: v for k, v in opts.items() if "key" not in k.lower()},
        "cases": [str(c.path) for c in cases], "every": every, "frames_limit": frames,
        "wall_s": wall,
        "motion_context": "ground truth: MotionHistory (last 3 distinct branches, a branch "
                          "enters after 2 consecutive frames) over the frames before",
    })
    write_metrics(report, out / "semantic.json")
    (out / "semantic.md").write_text(format_semantic(report))
    return report


# -- the table -------------------------------------------------------------------------
_COLUMNS = (("branch_precision", "Branch precision ↑"), ("branch_recall", "Branch recall ↑"),
            ("branch_f1", "Branch F1 ↑"), ("branch_acc", "Branch acc ↑"),
            ("depth_mae", "Depth MAE ↓"), ("depth_rmse", "Depth RMSE ↓"),
            ("lmk_f1_1", "Landmark F1@1 ↑"), ("lmk_f1_0.1", "Landmark F1@0.1 ↑"))


def _f(v: Any) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def _ms(p: Mapping[str, Any]) -> str:
    return "/".join("–" if p.get(k) is None else f"{p[k]:.1f}" for k in ("p50", "p95"))


def _rows(label: str, metrics: Mapping[str, Any], mc: bool) -> str:
    cells = [_f(metrics.get(k)) for k, _ in _COLUMNS]
    return (f"| {label} | {'✓' if mc else ''} | " + " | ".join(cells)
            + f" | {metrics.get('frames', 0)} | {metrics.get('rejected', 0)} |")


def format_semantic(report: Mapping[str, Any]) -> str:
    """semantic.json as Markdown in the layout of the paper's Tables 3 and 4: rows
    without / with the motion context (MC); columns branch-level localization
    (precision, recall, F1, accuracy), insertion depth (MAE, RMSE), landmark
    detection (F1@1, F1@0.1); then the same per case, and the notes."""
    backend = report.get("backend", "?")
    cases = [Path(c).name for c in report.get("cases", [])]
    w, wo = report[WITH], report[WITHOUT]
    head = ("| Method | MC | " + " | ".join(c[1] for c in _COLUMNS) + " | frames | rejected |")
    rule = "|" + "---|" * (len(_COLUMNS) + 4)
    lines = [f"# Semantic module: backend `{backend}`", "",
             f"{len(cases)} case(s): {', '.join(cases)}. Mean over cases.", "",
             head, rule,
             _rows(f"{backend} w/o MC", wo, False), _rows(backend, w, True), ""]
    if len(cases) > 1:
        lines += ["## Per case", "", head.replace("| Method |", "| Case |"), rule]
        for name in w["per_case"]:
            lines.append(_rows(f"{name} w/o MC", wo["per_case"][name], False))
            lines.append(_rows(name, w["per_case"][name], True))
        lines += ["", "## Pooled over all frames", "", head, rule,
                  _rows(f"{backend} w/o MC", wo["pooled"], False),
                  _rows(backend, w["pooled"], True), ""]
    every, limit = report.get("every", 1), report.get("frames_limit")
    sel = "every labelled frame" if every == 1 else f"one labelled frame in {every}"
    if limit is not None:
        sel += f", at most {limit} per case"

    def reasons(m: Mapping[str, Any]) -> str:
        r = m.get("rejected_reasons") or {}
        return ", ".join(f"{k} {v}" for k, v in r.items()) or "none"

    lines += [
        "Notes:", "",
        f"- Frames: {sel} (has_gt true). Each frame is proposed twice: with the motion "
        "context built from the ground-truth branches (MotionHistory: the last 3 distinct "
        "branches before the frame) and with none.",
        "- Branch precision, recall and F1 are macro averages over the branch classes "
        "(ground-truth and predicted names) of each case; the table shows the mean over "
        "cases (std and pooled values in semantic.json).",
        "- A rejected proposal counts as a wrong branch, and the frame's ground-truth "
        f"landmarks as missed. Rejected: {w.get('rejected', 0)} of {w.get('frames', 0)} "
        f"with MC ({reasons(w)}), {wo.get('rejected', 0)} of {wo.get('frames', 0)} without "
        f"({reasons(wo)}).",
        "- Insertion depth p in [0, 1]; MAE and RMSE only over frames whose branch is right.",
        "- Landmark F1@β: one-to-one matching by branch name, a hit within β·min(H, W) "
        "pixels of the frame.",
        f"- Wall time {report.get('wall_s', 0.0):.1f} s (backends built once per case); "
        f"backend latency p50/p95 {_ms(w['latency_ms'])} ms with MC, "
        f"{_ms(wo['latency_ms'])} ms without.",
        ""]
    return "\n".join(lines)
