"""Evaluate a result against its case: every metric of SPEC.md for one sequence,
metrics.json, a text table, and mean ± std over sequences.

Frame matching: frame ``i`` of the case (``labels[i]``, ``poses_gt[i]``, with
``labels[i].frame == i``) is matched to line ``i`` of the result's ``poses.tum`` (one
line per frame, in order) and to the ``frames.jsonl`` record whose ``frame`` is ``i``.
The timestamps of matched poses must agree to half a frame period; a result with more
poses than the case, or with shifted timestamps, raises :class:`InvalidCase`.

Frames whose label has ``has_gt`` false are skipped by every metric. A result with
fewer poses than the case leaves the last frames without an estimate: they are
counted in ``frames_missing``, left out of ATE, and count as failures in SR-5/SR-10.
A frame without a ``frames.jsonl`` record has no branch (wrong), no depth and no
landmarks (its ground-truth landmarks are false negatives); those frames are counted
in ``semantic_frames_missing``.

Values are floats (SR and branch scores as fractions in [0, 1]); a metric that cannot
be computed (no qualifying frame) is ``None`` in the returned dict and in JSON.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.geometry import Pose
from breathvl.io.case import (
    TRACKING_STATES,
    Case,
    FrameEstimate,
    FrameLabel,
    Result,
    read_case,
    read_result,
)
from breathvl.metrics.branch_metrics import branch_metrics, depth_errors
from breathvl.metrics.landmark_metrics import (
    Landmark,
    landmark_f1,
    landmark_threshold_px,
)
from breathvl.metrics.trajectory_metrics import TrajectoryMetrics, trajectory_metrics

METRIC_KEYS = ("ate_trans_mm", "ate_rot_deg", "sr5", "sr10", "branch_acc", "branch_precision",
               "branch_recall", "branch_f1", "depth_mae", "depth_rmse", "lmk_f1_0.1",
               "lmk_f1_1", "frames_evaluated")


def _clean(v: float) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def match_frames(case: Case, result: Result) -> tuple[list[Pose | None], list[FrameEstimate | None]]:
    """The result's pose and frame record for every case frame (``None`` where absent).

    Returns:
        Two lists of length ``len(case.labels)``, indexed by frame.
    Raises:
        InvalidCase: more poses than frames, timestamps that disagree, frame records
            outside the case or repeated.
    """
    n = len(case.labels)
    for i, lab in enumerate(case.labels):
        if lab.frame != i:
            raise InvalidCase(f"{case.path}: labels line {i + 1} is frame {lab.frame}, "
                              f"expected {i} (one label per frame, in order)")
    if len(result.poses) > n:
        raise InvalidCase(f"result {result.path} has {len(result.poses)} poses but case "
                          f"{case.path} has {n} frames")
    k = len(result.poses)
    if k:
        tol = 0.5 / case.fps
        dt = np.abs(np.asarray(result.timestamps[:k]) - np.asarray(case.timestamps[:k]))
        bad = np.flatnonzero(dt > tol)
        if len(bad):
            j = int(bad[0])
            raise InvalidCase(
                f"result {result.path}: pose {j} has t={result.timestamps[j]:.6f} s but case "
                f"frame {j} has t={case.timestamps[j]:.6f} s; poses.tum needs one line per "
                "frame, in order, with the case's timestamps")
    poses: list[Pose | None] = [*result.poses, *([None] * (n - k))]
    records: list[FrameEstimate | None] = [None] * n
    for rec in result.frames:
        if rec.frame >= n:
            raise InvalidCase(f"result {result.path}: frames.jsonl has frame {rec.frame} but "
                              f"the case has {n} frames")
        if records[rec.frame] is not None:
            raise InvalidCase(f"result {result.path}: frames.jsonl repeats frame {rec.frame}")
        records[rec.frame] = rec
    return poses, records


def _landmarks(lms: Sequence[Any]) -> list[Landmark]:
    return [(lm.name, float(lm.x), float(lm.y)) for lm in lms]


def evaluated_frames(case: Case) -> list[int]:
    """Indices of the frames with ground truth (``has_gt``)."""
    return [i for i, lab in enumerate(case.labels) if lab.has_gt]


def trajectory_errors(case: Case, result: Result) -> tuple[list[int], TrajectoryMetrics]:
    """Frame indices with ground truth and the trajectory metrics over them
    (per-frame error arrays aligned with the indices; used by the plots)."""
    poses, _ = match_frames(case, result)
    idx = evaluated_frames(case)
    return idx, trajectory_metrics([case.poses_gt[i] for i in idx], [poses[i] for i in idx])


@dataclass(frozen=True)
class FrameQuality:
    """Per evaluated frame (those with ground truth, in order): what the tracker said
    of itself and how far off it was. Lists hold None and arrays NaN where a frame
    has no record, no value or no pose."""

    states: list[str | None]
    confidences: list[float | None]
    spreads_mm: list[float | None]
    trans_errors_mm: NDArray[np.float64]
    rot_errors_deg: NDArray[np.float64]


def _frame_quality(recs: Sequence[FrameEstimate | None], traj: TrajectoryMetrics
                   ) -> FrameQuality:
    return FrameQuality([r.tracking_state if r is not None else None for r in recs],
                        [r.confidence if r is not None else None for r in recs],
                        [r.position_spread_mm if r is not None else None for r in recs],
                        traj.trans_errors_mm, traj.rot_errors_deg)


def frame_quality(case: Case, result: Result) -> FrameQuality:
    """The :class:`FrameQuality` of ``result`` on ``case`` (the bench pools it over
    cases for :func:`errors_by_tracking_state` and :func:`spread_calibration`)."""
    poses, records = match_frames(case, result)
    idx = evaluated_frames(case)
    traj = trajectory_metrics([case.poses_gt[i] for i in idx], [poses[i] for i in idx])
    return _frame_quality([records[i] for i in idx], traj)


def errors_by_tracking_state(states: Sequence[str | None],
                             trans_errors_mm: NDArray[np.float64],
                             rot_errors_deg: NDArray[np.float64] | None = None,
                             ) -> dict[str, Any] | None:
    """The translation (and rotation) error per tracking state.

    Args:
        states: per evaluated frame, the tracker's ``tracking_state`` (None where
            the frame has no record or the record none).
        trans_errors_mm: (N,) float64, mm, the same frames' errors (NaN where the
            frame has no pose).
        rot_errors_deg: (N,) float64, degrees, the same frames' rotation errors, or
            None (then the rotation keys are left out).
    Returns:
        None when no frame has a state; else, for every state of
        :data:`TRACKING_STATES` (in that order), ``{"frames", "fraction",
        "trans_mean_mm", "trans_median_mm"}`` (and ``"rot_median_deg"``,
        ``"rot_over_90_fraction"`` with rotation errors): the frames in that state,
        their fraction of the frames that have a state, the mean and median
        translation error over those of them with a pose, the median rotation error
        and the fraction more than 90° off (None when there is none).
    """
    if len(states) != len(trans_errors_mm):
        raise ValueError(f"{len(states)} tracking states for {len(trans_errors_mm)} errors")
    with_state = sum(s is not None for s in states)
    if with_state == 0:
        return None
    errors = np.asarray(trans_errors_mm, dtype=np.float64)
    rot = None if rot_errors_deg is None else np.asarray(rot_errors_deg, dtype=np.float64)
    out: dict[str, Any] = {}
    for state in TRACKING_STATES:
        mask = np.array([s == state for s in states], dtype=bool)
        e = errors[mask]
        e = e[np.isfinite(e)]
        row: dict[str, Any] = {
            "frames": int(mask.sum()), "fraction": float(mask.sum() / with_state),
            "trans_mean_mm": float(np.mean(e)) if len(e) else None,
            "trans_median_mm": float(np.median(e)) if len(e) else None}
        if rot is not None:
            r = rot[mask]
            r = r[np.isfinite(r)]
            row["rot_median_deg"] = float(np.median(r)) if len(r) else None
            row["rot_over_90_fraction"] = float(np.mean(r > 90.0)) if len(r) else None
        out[state] = row
    return out


CONFIDENCE_BINS = 10
"""The calibration table's confidence bins: deciles of [0, 1]."""


def spread_calibration(spreads_mm: Sequence[float | None], confidences: Sequence[float | None],
                       trans_errors_mm: NDArray[np.float64],
                       rot_errors_deg: NDArray[np.float64]) -> dict[str, Any] | None:
    """How well ``position_spread_mm`` and ``confidence`` describe the true error.

    Args:
        spreads_mm, confidences: per evaluated frame, the record's values (None where
            the frame has no record or the record none).
        trans_errors_mm, rot_errors_deg: (N,) the same frames' errors (NaN where the
            frame has no pose).
    Returns:
        None when no frame has a spread; else ``{"frames", "spread_coverage",
        "spread_median_mm", "by_confidence": [...]}``: the frames with a pose and a
        spread, the fraction of them whose translation error is within the spread
        (a calibrated 90 % radius covers about 0.9), the median spread, and per
        confidence decile ``[k/10, (k+1)/10)`` (the last one closed) ``{"low",
        "high", "frames", "trans_median_mm", "rot_median_deg"}``.
    """
    err = np.asarray(trans_errors_mm, dtype=np.float64)
    rot = np.asarray(rot_errors_deg, dtype=np.float64)
    if not (len(spreads_mm) == len(confidences) == len(err) == len(rot)):
        raise ValueError("spreads, confidences and errors must have one value per frame")
    spread = np.array([np.nan if s is None else float(s) for s in spreads_mm])
    conf = np.array([np.nan if c is None else float(c) for c in confidences])
    ok = np.isfinite(spread) & np.isfinite(err)
    if not ok.any():
        return None
    bins = []
    for k in range(CONFIDENCE_BINS):
        lo, hi = k / CONFIDENCE_BINS, (k + 1) / CONFIDENCE_BINS
        m = np.isfinite(conf) & np.isfinite(err) & (conf >= lo) & (
            (conf <= hi) if k == CONFIDENCE_BINS - 1 else (conf < hi))
        bins.append({"low": lo, "high": hi, "frames": int(m.sum()),
                     "trans_median_mm": float(np.median(err[m])) if m.any() else None,
                     "rot_median_deg": float(np.median(rot[m])) if m.any() else None})
    return {"frames": int(ok.sum()), "spread_coverage": float(np.mean(err[ok] <= spread[ok])),
            "spread_median_mm": float(np.median(spread[ok])), "by_confidence": bins}


def evaluate(case: Case, result: Result) -> dict[str, Any]:
    """Every metric of SPEC.md for one sequence (conventions in the module docstring).

    Returns:
        A JSON-ready dict with the keys of :data:`METRIC_KEYS` (ATE in mm and degrees,
        SR and branch scores as fractions, depth errors unitless, landmark F1) and:
        ``frames_total``, ``frames_missing`` (evaluated frames without a pose),
        ``semantic_frames_missing`` (evaluated frames without a frames.jsonl record),
        ``branch_frames`` (evaluated frames with a ground-truth branch name; a labelled
        frame whose branch is null is left out of the branch and depth metrics),
        ``depth_frames`` (frames entering depth MAE/RMSE), ``lmk_counts_0.1`` and
        ``lmk_counts_1`` ({tp, fp, fn}), ``branch_per_class`` ({name: {tp, fp, fn,
        support, precision, recall, f1}}); and ``by_tracking_state`` (the
        translation error per tracking state, :func:`errors_by_tracking_state`) when
        the result's ``frames.jsonl`` has a ``tracking_state``; and ``calibration``
        (:func:`spread_calibration`) when it has a ``position_spread_mm``.
    """
    poses, records = match_frames(case, result)
    idx = evaluated_frames(case)
    labels: list[FrameLabel] = [case.labels[i] for i in idx]
    recs = [records[i] for i in idx]

    traj = trajectory_metrics([case.poses_gt[i] for i in idx], [poses[i] for i in idx])

    # a labelled frame without a branch name (outside the tree) has no branch truth
    named = [j for j, lab in enumerate(labels) if lab.branch is not None]
    gt_branch = [str(labels[j].branch) for j in named]
    pred_branch = [recs[j].branch if recs[j] is not None else None for j in named]  # type: ignore[union-attr]
    br = branch_metrics(gt_branch, pred_branch)
    mae, rmse, n_depth = depth_errors(
        gt_branch, [labels[j].insertion_depth for j in named], pred_branch,
        [recs[j].insertion_depth if recs[j] is not None else None for j in named])  # type: ignore[union-attr]

    pairs = [(_landmarks(lab.landmarks), _landmarks(r.landmarks) if r is not None else [])
             for lab, r in zip(labels, recs, strict=True)]
    w, h = case.intrinsics.width, case.intrinsics.height
    f1_01, c01 = landmark_f1(pairs, landmark_threshold_px(0.1, w, h))
    f1_1, c1 = landmark_f1(pairs, landmark_threshold_px(1.0, w, h))

    quality = _frame_quality(recs, traj)
    by_state = errors_by_tracking_state(quality.states, quality.trans_errors_mm,
                                        quality.rot_errors_deg)
    calibration = spread_calibration(quality.spreads_mm, quality.confidences,
                                     quality.trans_errors_mm, quality.rot_errors_deg)

    return {
        "ate_trans_mm": _clean(traj.ate_trans_mm),
        "ate_rot_deg": _clean(traj.ate_rot_deg),
        "sr5": _clean(traj.sr5),
        "sr10": _clean(traj.sr10),
        "branch_acc": _clean(br.accuracy),
        "branch_precision": _clean(br.precision),
        "branch_recall": _clean(br.recall),
        "branch_f1": _clean(br.f1),
        "depth_mae": _clean(mae),
        "depth_rmse": _clean(rmse),
        "lmk_f1_0.1": float(f1_01),
        "lmk_f1_1": float(f1_1),
        "frames_evaluated": len(idx),
        "frames_total": len(case.labels),
        "frames_missing": traj.frames_missing,
        "semantic_frames_missing": sum(1 for r in recs if r is None),
        "branch_frames": br.frames,
        "depth_frames": n_depth,
        "lmk_counts_0.1": {"tp": c01.tp, "fp": c01.fp, "fn": c01.fn},
        "lmk_counts_1": {"tp": c1.tp, "fp": c1.fp, "fn": c1.fn},
        "branch_per_class": {
            name: {"tp": c.tp, "fp": c.fp, "fn": c.fn, "support": c.support,
                   "precision": c.precision, "recall": c.recall, "f1": c.f1}
            for name, c in br.per_class.items()},
        **({} if by_state is None else {"by_tracking_state": by_state}),
        **({} if calibration is None else {"calibration": calibration}),
    }


def write_metrics(metrics: Mapping[str, Any], path: str | Path) -> Path:
    """Write ``metrics`` as JSON (NaN written as null)."""
    p = Path(path)

    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [fix(x) for x in v]
        return v

    p.write_text(json.dumps(fix(dict(metrics)), indent=2, allow_nan=False) + "\n")
    return p


def evaluate_folders(case_dir: str | Path, result_dir: str | Path,
                     out_dir: str | Path | None = None) -> dict[str, Any]:
    """Read a case folder and a result folder, evaluate, write ``metrics.json``.

    Needs only camera.json, poses_gt.tum and labels.jsonl of the case (no mesh, no
    video) and poses.tum (+ frames.jsonl when present) of the result.

    Args:
        out_dir: where ``metrics.json`` goes; default the result folder.
    Returns:
        The metrics of :func:`evaluate` plus ``case`` and ``result`` (the folder paths).
    Raises:
        InvalidCase: missing or inconsistent files.
    """
    case = read_case(case_dir)
    result = read_result(result_dir)
    metrics = {**evaluate(case, result), "case": str(case_dir), "result": str(result_dir)}
    out = Path(out_dir) if out_dir is not None else Path(result_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_metrics(metrics, out / "metrics.json")
    return metrics


_TABLE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("ate_trans_mm", "ATE translation", "mm"),
    ("ate_rot_deg", "ATE rotation", "deg"),
    ("sr5", "SR-5 (error <= 5 mm)", "%"),
    ("sr10", "SR-10 (error <= 10 mm)", "%"),
    ("branch_acc", "branch accuracy", ""),
    ("branch_precision", "branch precision (macro)", ""),
    ("branch_recall", "branch recall (macro)", ""),
    ("branch_f1", "branch F1 (macro)", ""),
    ("depth_mae", "insertion depth MAE", "p"),
    ("depth_rmse", "insertion depth RMSE", "p"),
    ("lmk_f1_0.1", "landmark F1@0.1", ""),
    ("lmk_f1_1", "landmark F1@1", ""),
)


def metric_rows(metrics: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(label, formatted value) rows of the main metrics; accepts the output of
    :func:`evaluate` or of :func:`aggregate_metrics` (then "mean ± std")."""

    def fmt(v: Any, unit: str) -> str:
        if isinstance(v, Mapping):
            m, s = v.get("mean"), v.get("std")
            if m is None:
                return "n/a"
            return f"{fmt(m, unit)} ± {fmt(s, unit) if s is not None else 'n/a'}"
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return "n/a"
        if unit == "%":
            return f"{100.0 * float(v):.1f} %"
        return f"{float(v):.3f}" + (f" {unit}" if unit in ("mm", "deg") else "")

    rows = [(label, fmt(metrics.get(key), unit)) for key, label, unit in _TABLE_ROWS]
    fe = metrics.get("frames_evaluated")
    if isinstance(fe, Mapping):
        rows.append(("frames evaluated", fmt(fe, "")))
    elif fe is not None:
        extra = [f"{metrics[k]} {name}" for k, name in
                 (("frames_total", "total"), ("frames_missing", "without pose"))
                 if metrics.get(k) is not None]
        rows.append(("frames evaluated", f"{fe}" + (f" ({', '.join(extra)})" if extra else "")))
    by_state = metrics.get("by_tracking_state")
    if isinstance(by_state, Mapping):
        for state, v in by_state.items():
            rows.append((f"state {state}",
                         f"{fmt(v.get('fraction'), '%')} of frames, error mean "
                         f"{fmt(v.get('trans_mean_mm'), 'mm')}, median "
                         f"{fmt(v.get('trans_median_mm'), 'mm')}"))
    return rows


def format_metrics_table(metrics: Mapping[str, Any]) -> str:
    """The main metrics as an aligned two-column text table."""
    rows = [("metric", "value"), *metric_rows(metrics)]
    width = max(len(r[0]) for r in rows)
    lines = [f"{a:<{width}}  {b}" for a, b in rows]
    lines.insert(1, "-" * (width + 2 + max(len(r[1]) for r in rows)))
    return "\n".join(lines)


def aggregate_metrics(per_sequence: Sequence[Mapping[str, Any]],
                      ddof: int = 0) -> dict[str, dict[str, float | int | None]]:
    """Mean ± std over sequences of every numeric top-level metric.

    Values that are ``None`` or NaN (a metric undefined for that sequence) are left
    out of that metric's mean and std; booleans, strings and nested dicts are ignored.

    Args:
        per_sequence: per-sequence metric dicts (as returned by :func:`evaluate`).
        ddof: delta degrees of freedom of the std (0: population std, numpy's default).
    Returns:
        {key: {"mean": float | None, "std": float | None, "n": sequences used}}.
    """
    keys: list[str] = []
    for m in per_sequence:
        for k, v in m.items():
            if k not in keys and isinstance(v, int | float) and not isinstance(v, bool):
                keys.append(k)
    out: dict[str, dict[str, float | int | None]] = {}
    for k in keys:
        vals = np.array([float(m[k]) for m in per_sequence
                         if isinstance(m.get(k), int | float) and not isinstance(m.get(k), bool)
                         and math.isfinite(float(m[k]))], dtype=np.float64)
        if len(vals) == 0:
            out[k] = {"mean": None, "std": None, "n": 0}
        else:
            std = float(np.std(vals, ddof=ddof)) if len(vals) > ddof else None
            out[k] = {"mean": float(np.mean(vals)), "std": std, "n": int(len(vals))}
    return out
