"""The scores of ``breathvl perception eval`` (:mod:`breathvl.evaluation.perception`):
pure functions of estimates and ground truth, per frame and per case.

Depth (the standard monocular-depth metrics), per frame over the valid pixels
(ground truth finite and > 0, estimate finite and > 0), after median scaling
``s = median(gt) / median(pred)``:

* ``abs_rel`` = mean(|s·pred - gt| / gt);
* ``delta1`` = share of pixels with max(s·pred / gt, gt / (s·pred)) < 1.25.

A frame without a valid pixel is left out (counted in ``skipped_frames``). The
frame values are averaged within a case; the reported value is the mean over cases
(``std``: population std over cases; ``per_case``: each case's). An estimate that
keeps the frame's distorted pixels is resampled to the pinhole view first
(:func:`pinhole_map`, :func:`to_pinhole`).

Landmarks: F1@β of :mod:`breathvl.metrics.landmark_metrics` (one-to-one matching by
name, a hit within β·min(H, W) frame pixels), counts summed over a case's frames
(micro F1 per case), then mean and std over cases; precision and recall likewise.
Model detections are kept when their visibility exceeds ``LANDMARK_THRESHOLD``
(:func:`keep_confident`, the tracker's rule); lumens are named among the branches of
:func:`lumen_candidates`.

Latency: p50 and p95 of the call times, ms (:func:`latency_summary`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap, VisibleLandmark
from breathvl.errors import BreathVLError
from breathvl.geometry import Intrinsics, Pose
from breathvl.metrics.evaluate import aggregate_metrics
from breathvl.metrics.landmark_metrics import (
    BETAS,
    Landmark,
    LandmarkCounts,
    landmark_threshold_px,
    match_landmarks,
)
from breathvl.metrics.summary import summarize_values
from breathvl.perception.base import LandmarkDetection
from breathvl.semantic.consistency import keep_landmarks
from breathvl.tracking.tracker import TrackerSettings

LANDMARK_THRESHOLD = TrackerSettings().landmark_threshold
"""A model landmark is kept when its visibility exceeds this (the tracker's rule)."""

CANDIDATE_DISTANCE_MM = 60.0
"""How far a branch's landmark may be to be a lumen's name: the labels' max_distance
(:func:`breathvl.sim.labels.label_frame`)."""

DELTA1_RATIO = 1.25
DEPTH_KEYS = ("abs_rel", "delta1")
LANDMARK_KEYS = tuple(f"{m}_{b:g}" for b in BETAS for m in ("f1", "precision", "recall"))
"""``f1_0.1``, ``precision_0.1``, ``recall_0.1``, ``f1_1``, ``precision_1``, ``recall_1``."""


# -- depth: pure functions ------------------------------------------------------------
def valid_depth_mask(pred: NDArray[np.floating[Any]], gt: NDArray[np.floating[Any]]
                     ) -> NDArray[np.bool_]:
    """(H, W) True where both the ground truth and the estimate are finite and > 0."""
    with np.errstate(invalid="ignore"):
        ok: NDArray[np.bool_] = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    return ok


def depth_errors(pred: NDArray[np.floating[Any]], gt: NDArray[np.floating[Any]]
                 ) -> tuple[float, float]:
    """(abs_rel, delta1) of one frame after median scaling (module docstring).

    Args:
        pred: (H, W) relative depth, any positive scale (larger is farther).
        gt: (H, W) ground-truth z-depth, mm; 0 (or not finite) where unknown.
    Returns:
        (abs_rel >= 0, delta1 in [0, 1]); (nan, nan) when no pixel is valid.
    Raises:
        BreathVLError: the two maps differ in shape.
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape:
        raise BreathVLError(f"depth estimate has shape {p.shape} but the ground truth "
                            f"has {g.shape}")
    ok = valid_depth_mask(p, g)
    if not ok.any():
        return math.nan, math.nan
    p, g = p[ok], g[ok]
    sp = p * (float(np.median(g)) / float(np.median(p)))
    abs_rel = float(np.mean(np.abs(sp - g) / g))
    delta1 = float(np.mean(np.maximum(sp / g, g / sp) < DELTA1_RATIO))
    return abs_rel, delta1


def depth_case_scores(frame_errors: Sequence[tuple[float, float]]) -> dict[str, Any]:
    """A case's depth metrics from its frames' :func:`depth_errors`: the mean over the
    frames that have a value (``abs_rel``, ``delta1``; nan when none), ``frames``
    (frames with a value) and ``skipped_frames`` (frames without a valid pixel)."""
    kept = [e for e in frame_errors if not (math.isnan(e[0]) or math.isnan(e[1]))]
    a = np.asarray(kept, dtype=np.float64).reshape(-1, 2)
    mean = a.mean(axis=0) if len(a) else np.full(2, math.nan)
    return {"abs_rel": float(mean[0]), "delta1": float(mean[1]), "frames": len(kept),
            "skipped_frames": len(frame_errors) - len(kept)}


def pinhole_map(intrinsics: Intrinsics) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """cv2.remap maps taking a distorted frame-pixel image to the undistorted pinhole
    view of the same size and K (corner-origin K shifted to OpenCV's centre origin)."""
    k = intrinsics
    k_cv = k.K - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    mx, my = cv2.initUndistortRectifyMap(k_cv, np.asarray(k.distortion), None, k_cv,
                                         (k.width, k.height), cv2.CV_32FC1)
    return np.asarray(mx, np.float32), np.asarray(my, np.float32)


def to_pinhole(depth: NDArray[np.float32],
               maps: tuple[NDArray[np.float32], NDArray[np.float32]]) -> NDArray[np.float32]:
    """A depth estimate in distorted frame pixels resampled to the pinhole view
    (bilinear; 0 = invalid outside the frame)."""
    out = cv2.remap(depth, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0.0)
    return np.asarray(out, dtype=np.float32)


# -- landmarks: pure functions --------------------------------------------------------
def _points(items: Sequence[Any]) -> list[Landmark]:
    return [(str(it.name), float(it.x), float(it.y)) for it in items]


def landmark_frame_counts(gt: Sequence[Any], pred: Sequence[Any], width: int, height: int
                          ) -> dict[float, LandmarkCounts]:
    """One frame's counts at every β of SPEC.md (``BETAS``).

    Args:
        gt, pred: objects with ``name``, ``x``, ``y`` (frame pixels, corner origin).
        width, height: the frame's size, px (hit radius β·min(W, H)).
    """
    g, p = _points(gt), _points(pred)
    return {b: match_landmarks(g, p, landmark_threshold_px(b, width, height)) for b in BETAS}


def landmark_case_scores(counts: Mapping[float, LandmarkCounts], frames: int) -> dict[str, Any]:
    """A case's landmark metrics from its summed counts per β: ``f1_<β>``,
    ``precision_<β>``, ``recall_<β>`` (micro, from the sums), ``counts_<β>``
    ({tp, fp, fn}) and ``frames``. All nan when ``frames`` is 0 (F1 would be 1)."""
    out: dict[str, Any] = {}
    for b in BETAS:
        c = counts.get(b, LandmarkCounts())
        none = frames == 0
        out[f"f1_{b:g}"] = math.nan if none else c.f1
        out[f"precision_{b:g}"] = math.nan if none else c.precision
        out[f"recall_{b:g}"] = math.nan if none else c.recall
        out[f"counts_{b:g}"] = {"tp": c.tp, "fp": c.fp, "fn": c.fn}
    out["frames"] = frames
    return out


def keep_confident(detections: Sequence[LandmarkDetection],
                   threshold: float = LANDMARK_THRESHOLD) -> list[LandmarkDetection]:
    """The model detections the tracker would keep: visibility > ``threshold``."""
    return keep_landmarks(list(detections), np.ones(len(detections)), threshold=threshold)


def lumen_candidates(amap: AirwayMap, pose: Pose, intrinsics: Intrinsics, branch: str
                     ) -> list[VisibleLandmark]:
    """The branches a lumen may be named after at ``pose`` in ``branch``: those whose
    landmark is visible within ``CANDIDATE_DISTANCE_MM``, other than ``branch`` and its
    ancestors (the candidate set of the ground-truth labels)."""
    exclude = {branch, *amap.tree.ancestors(branch)}
    return amap.visible_branches(pose, intrinsics, max_distance=CANDIDATE_DISTANCE_MM,
                                 exclude=exclude)


def latency_summary(values_ms: Sequence[float]) -> dict[str, Any]:
    """{``p50``, ``p95``: ms (numpy's linear percentiles; None when empty), ``n``: calls}."""
    return {**summarize_values(values_ms), "n": len(values_ms)}


def summarize_cases(per_case: Mapping[str, Mapping[str, Any]], keys: Sequence[str]
                    ) -> dict[str, Any]:
    """Mean over cases of each of ``keys`` (nan where no case has a value), ``std``
    (population std over cases) and ``per_case``."""
    agg = aggregate_metrics([{k: m[k] for k in keys} for m in per_case.values()])
    mean = {k: agg[k]["mean"] if k in agg and agg[k]["mean"] is not None else math.nan
            for k in keys}
    return {**mean, "std": {k: agg[k]["std"] if k in agg else None for k in keys},
            "per_case": {n: dict(m) for n, m in per_case.items()}}
