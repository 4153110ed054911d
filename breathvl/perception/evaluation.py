"""The perception backends alone, against a case's ground truth: relative depth,
landmarks and latency (``breathvl perception eval``).

Frames scored: the first ``frames`` frames of each case (all when None) whose label
has ``has_gt`` true; the others are skipped by every metric (SPEC.md). A stateful
backend (the lumen tracker) still sees every frame, in order.

Depth backends: ``shading`` (:class:`~breathvl.perception.depth.ShadingDepthEstimator`
on the case's camera) and ``onnx`` (:class:`~breathvl.perception.onnx_models.
OnnxDepthEstimator`) when a model is given or shipped. Ground truth: z-depth in mm,
0 = no surface, undistorted pinhole view of the frame, at the frame's size: the
case's ``depth.npz`` when there is one, else the ray cast of the map's mesh at the
ground-truth pose through every pixel centre (:func:`breathvl.airway.raycast.z_depth_image`, as
``BronchoscopeRenderer.render_depth``, which writes depth.npz). An estimate that
keeps the frame's distorted pixels (``undistorts`` false) is resampled to the
pinhole view first (:func:`to_pinhole`; nothing to do for distortion-free cameras).
Metrics (the standard monocular-depth ones), per frame over the valid pixels (ground
truth finite and > 0, estimate finite and > 0), after median scaling
``s = median(gt) / median(pred)``:

* ``abs_rel`` = mean(|s·pred - gt| / gt);
* ``delta1`` = share of pixels with max(s·pred / gt, gt / (s·pred)) < 1.25.

A frame without a valid pixel is left out (counted in ``skipped_frames``). The
frame values are averaged within a case; the reported value is the mean over cases
(``std``: population std over cases; ``per_case``: each case's). Estimates are
scored as z-depth whatever their :class:`~breathvl.perception.base.DepthResponse`
(the shading estimate is about d^0.8 · cos(incidence)^-0.32, so part of its error is
that it is not z-depth): the question answered is how well each backend gives the
depth a network is trained to give.

Landmark backends: ``lumens`` (:class:`~breathvl.perception.lumens.LumenDetector`
over every frame in order, named by :func:`~breathvl.perception.lumens.
assign_branches` after the branches visible from the *ground-truth* pose, the
candidate set of the labels (:func:`lumen_candidates`); the tracker names lumens at
its own estimate and among fewer branches, so this is an upper bound of what the
tracker gets from its lumens; every named lumen is kept, as the tracker does) and
``onnx`` (:class:`~breathvl.perception.landmarks.OnnxLandmarkDetector`) when a model
is given or shipped, keeping detections whose visibility exceeds
``TrackerSettings().landmark_threshold`` (0.5, strictly, as the tracker's
:func:`~breathvl.semantic.consistency.keep_landmarks`). Metrics: F1@β of
:mod:`breathvl.evaluation.landmark_metrics` (one-to-one matching by name, a hit within
β·min(H, W) frame pixels), counts summed over a case's frames (micro F1 per case),
then mean and std over cases; precision and recall likewise.

Latency: wall time of each backend call per frame (``time.perf_counter``, ms),
p50 and p95 over every call of all cases, under ``depth/<backend>`` (``estimate``)
and ``landmarks/<backend>`` (``detect``; for ``lumens`` the detection and tracking
on every frame, not the naming, which needs the ground truth and takes
microseconds). Depth and onnx landmarks run on the scored frames only.

``OUT/perception.json``::

    {"depth": {BACKEND: {"abs_rel", "delta1", "std": {...}, "frames", "skipped_frames",
                         "per_case": {CASE: {...}}, ...}},
     "landmarks": {BACKEND: {"f1_0.1", "f1_1", "precision_0.1", "recall_0.1",
                             "precision_1", "recall_1", "std": {...}, "frames",
                             "counts_0.1": {tp, fp, fn}, "counts_1", "per_case", ...}},
     "latency_ms": {"depth/shading": {"p50", "p95", "n"}, ...},
     "cases": [...], "frames_limit": N, "ground_truth_depth": {CASE: SOURCE},
     "models": {"depth": PATH, "landmarks": PATH}, "providers": [...], "wall_s": s}

``OUT/perception.md`` holds the same numbers as Markdown tables.
"""

from __future__ import annotations

import math
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap, VisibleLandmark
from breathvl.airway.raycast import z_depth_image
from breathvl.errors import BreathVLError, InvalidCase
from breathvl.evaluation.bench import p50_p95
from breathvl.evaluation.evaluate import aggregate_metrics, write_metrics
from breathvl.evaluation.landmark_metrics import (
    BETAS,
    Landmark,
    LandmarkCounts,
    landmark_threshold_px,
    match_landmarks,
)
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import Case, FrameLabel, read_case
from breathvl.io.video import read_frames
from breathvl.perception.base import (
    DepthEstimator,
    LandmarkDetection,
    LandmarkDetector,
)
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.lumens import LumenDetector, assign_branches
from breathvl.perception.shipped import configured_model, shipped_model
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
    return {**p50_p95(values_ms), "n": len(values_ms)}


def summarize_cases(per_case: Mapping[str, Mapping[str, Any]], keys: Sequence[str]
                    ) -> dict[str, Any]:
    """Mean over cases of each of ``keys`` (nan where no case has a value), ``std``
    (population std over cases) and ``per_case``."""
    agg = aggregate_metrics([{k: m[k] for k in keys} for m in per_case.values()])
    mean = {k: agg[k]["mean"] if k in agg and agg[k]["mean"] is not None else math.nan
            for k in keys}
    return {**mean, "std": {k: agg[k]["std"] if k in agg else None for k in keys},
            "per_case": {n: dict(m) for n, m in per_case.items()}}


# -- case files -----------------------------------------------------------------------
def read_depth_npz(path: str | Path, frames: int, width: int, height: int
                   ) -> NDArray[np.float16]:
    """The ``depth`` array of a case's depth.npz, checked against the case.

    Returns:
        (frames, height, width) z-depth, mm (float16 as written), 0 = no surface.
    Raises:
        InvalidCase: unreadable file, no ``depth`` array, or another frame count or
            size than the case's video.
    """
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as data:
            if "depth" not in data.files:
                have = ", ".join(data.files) or "none"
                raise InvalidCase(f"{p} has no array 'depth' (it has {have}); write it with "
                                  "`breathvl sim case --depth`")
            depth = np.asarray(data["depth"])
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise InvalidCase(f"{p} is not a readable .npz file: {err}") from None
    if depth.ndim != 3:
        raise InvalidCase(f"{p}: 'depth' must be (frames, H, W), got shape {depth.shape}")
    if depth.shape[0] != frames:
        raise InvalidCase(f"{p} holds {depth.shape[0]} depth maps but the case has {frames} "
                          "frames (labels.jsonl, poses_gt.tum)")
    if depth.shape[1:] != (height, width):
        raise InvalidCase(f"{p} holds {depth.shape[2]}x{depth.shape[1]} px depth maps but the "
                          f"video is {width}x{height} px (camera.json)")
    return depth  # type: ignore[return-value]


class GroundTruthDepth:
    """A case's ground-truth z-depth per frame: depth.npz when present, else the ray
    cast of its map (module docstring). ``source`` says which."""

    def __init__(self, case: Case, amap: AirwayMap) -> None:
        k = case.intrinsics
        self.width, self.height = k.width, k.height
        npz = case.path / "depth.npz"
        self._stack: NDArray[np.float16] | None = None
        if npz.exists():
            self._stack = read_depth_npz(npz, len(case.labels), k.width, k.height)
            self.source = "depth.npz"
        else:
            self.source = "ray cast"
        self._amap = amap
        self._intrinsics = k
        self._rays: NDArray[np.float64] | None = None

    def __call__(self, index: int, pose: Pose) -> NDArray[np.float32]:
        """(H, W) float32 z-depth of frame ``index`` (ground-truth ``pose``), mm."""
        if self._stack is not None:
            return self._stack[index].astype(np.float32)
        if self._rays is None:
            self._rays = self._intrinsics.pixel_rays()
        return z_depth_image(self._amap.raycaster, pose.position, pose.rotation, self._rays,
                             self.width, self.height)


# -- running the backends -------------------------------------------------------------
@dataclass
class CaseScores:
    """One case's per-backend metrics (``depth_case_scores``, ``landmark_case_scores``)."""

    depth: dict[str, dict[str, Any]] = field(default_factory=dict)
    landmarks: dict[str, dict[str, Any]] = field(default_factory=dict)
    ground_truth_depth: str = ""


@contextmanager
def _timed(latency: dict[str, list[float]], key: str) -> Iterator[None]:
    """Append the wall time of the block, ms, to ``latency[key]``."""
    t = time.perf_counter()
    yield
    latency.setdefault(key, []).append((time.perf_counter() - t) * 1e3)


def _load_map(case: Case) -> AirwayMap:
    missing = [f for f in ("airway.ply", "centerline.json") if not (case.path / f).is_file()]
    if missing:
        raise InvalidCase(f"case folder {case.path} lacks {', '.join(missing)} (the map)")
    amap: AirwayMap = case.load_map()
    return amap


def scored_frames(labels: Sequence[FrameLabel], frames: int | None) -> int:
    """How many leading frames of a case are evaluated (``frames`` None = all)."""
    return len(labels) if frames is None else min(frames, len(labels))


def evaluate_case(case: Case, depth_estimators: Mapping[str, DepthEstimator],
                  landmark_detectors: Mapping[str, LandmarkDetector], frames: int | None,
                  latency: dict[str, list[float]],
                  on_frame: Callable[[], None] | None = None) -> CaseScores:
    """Run the backends over the first ``frames`` frames of ``case`` and score them.

    Args:
        depth_estimators: by backend name; each must accept the case's frames.
        landmark_detectors: by backend name (``lumens`` is always run in addition).
        frames: at most this many leading frames (None = all).
        latency: per latency key, the call times in ms; appended to.
        on_frame: called after every frame (a progress bar).
    Raises:
        InvalidCase: the map or video missing, a video shorter than the labels or of
            another size than camera.json, a bad depth.npz, no frame with ground truth.
    """
    k = case.intrinsics
    n = scored_frames(case.labels, frames)
    for i, lab in enumerate(case.labels[:n]):
        if lab.frame != i:
            raise InvalidCase(f"{case.path}: labels.jsonl line {i + 1} is frame {lab.frame}, "
                              f"expected {i} (one line per frame, in order)")
    labelled = [i for i in range(n) if case.labels[i].has_gt]
    if not labelled:
        raise InvalidCase(f"case {case.path} has no frame with ground truth (has_gt) among "
                          f"its first {n} frames")
    amap = _load_map(case)
    gt_depth = GroundTruthDepth(case, amap)
    maps = pinhole_map(k) if k.has_distortion else None
    lumens = LumenDetector()
    depth_err: dict[str, list[tuple[float, float]]] = {b: [] for b in depth_estimators}
    lmk_counts: dict[str, dict[float, LandmarkCounts]] = {
        b: {beta: LandmarkCounts() for beta in BETAS} for b in ("lumens", *landmark_detectors)}
    seen = -1
    for i, frame in enumerate(read_frames(case.video_path)):
        if i >= n:
            break
        seen = i
        if frame.shape[:2] != (k.height, k.width):
            raise InvalidCase(f"{case.video_path}: frame {i} is {frame.shape[1]}x"
                              f"{frame.shape[0]} px but camera.json says {k.width}x{k.height}")
        with _timed(latency, "landmarks/lumens"):
            found = lumens.detect(frame)
        label, pose = case.labels[i], case.poses_gt[i]
        if label.has_gt:
            gt = gt_depth(i, pose)
            for name, est in depth_estimators.items():
                with _timed(latency, f"depth/{name}"):
                    pred = est.estimate(frame)
                if maps is not None and not est.undistorts:
                    pred = to_pinhole(pred, maps)
                depth_err[name].append(depth_errors(pred, gt))
            preds: dict[str, list[LandmarkDetection]] = {}
            if label.branch is not None:
                cands = lumen_candidates(amap, pose, k, label.branch)
                preds["lumens"] = assign_branches(found, cands, (k.width, k.height))
            else:  # a labelled frame outside the tree: no branch to name lumens from
                preds["lumens"] = []
            for name, det in landmark_detectors.items():
                with _timed(latency, f"landmarks/{name}"):
                    raw = det.detect(frame)
                preds[name] = keep_confident(raw)
            for name, pred_lms in preds.items():
                c = landmark_frame_counts(label.landmarks, pred_lms, k.width, k.height)
                lmk_counts[name] = {b: lmk_counts[name][b] + c[b] for b in BETAS}
        if on_frame is not None:
            on_frame()
    if seen + 1 < n:
        raise InvalidCase(f"{case.video_path} has {seen + 1} frames but labels.jsonl labels "
                          f"{len(case.labels)}")
    return CaseScores(
        depth={b: depth_case_scores(e) for b, e in depth_err.items()},
        landmarks={b: landmark_case_scores(c, len(labelled)) for b, c in lmk_counts.items()},
        ground_truth_depth=gt_depth.source)


def parse_providers(text: str | None) -> list[str] | None:
    """``"CUDAExecutionProvider,CPUExecutionProvider"`` -> the list (None stays None)."""
    if text is None:
        return None
    out = [p.strip() for p in text.split(",") if p.strip()]
    if not out:
        raise BreathVLError("--providers needs at least one provider name, e.g. "
                            "CPUExecutionProvider")
    return out


def resolve_model(task: str, given: str | Path | None, shipped: bool) -> Path | None:
    """The model file of ``task``: ``given`` (a path, or ``shipped``), else the shipped
    one when ``shipped`` (None when nothing is shipped)."""
    if given is not None:
        return configured_model(given, task)
    return shipped_model(task) if shipped else None


def evaluate_perception(case_dirs: Sequence[str | Path], out_dir: str | Path,
                        depth_model: str | Path | None = None,
                        landmark_model: str | Path | None = None, shipped: bool = True,
                        frames: int | None = None, providers: Sequence[str] | None = None,
                        progress: bool = False) -> dict[str, Any]:
    """Evaluate every available perception backend on ``case_dirs``; write
    ``perception.json`` and ``perception.md`` into ``out_dir`` (module docstring).

    Args:
        depth_model, landmark_model: ONNX models (card beside them); None = the
            shipped one when ``shipped`` and there is one, else no onnx backend.
        frames: at most this many leading frames per case (None = all).
        providers: onnxruntime execution providers (None = CPU).
        progress: show a progress bar (tqdm, stderr).
    Returns:
        The content of perception.json.
    Raises:
        InvalidCase: a folder that is not a case (or see :func:`evaluate_case`),
            repeated case folder names, ``frames`` < 1.
        InvalidModel, ProviderUnavailable: a model that cannot be used.
    """
    if frames is not None and frames < 1:
        raise InvalidCase(f"--frames must be at least 1, got {frames}")
    if not case_dirs:
        raise InvalidCase("give at least one case folder")
    cases = [read_case(d) for d in case_dirs]
    names = [c.path.resolve().name for c in cases]
    if len(set(names)) != len(names):
        raise InvalidCase("case folder names must be distinct (they name the per-case "
                          f"results): {', '.join(names)}")
    prov = list(providers) if providers is not None else None
    depth_path = resolve_model("depth", depth_model, shipped)
    lmk_path = resolve_model("landmarks", landmark_model, shipped)
    onnx_depth: DepthEstimator | None = None
    landmark_detectors: dict[str, LandmarkDetector] = {}
    if depth_path is not None:
        from breathvl.perception.onnx_models import OnnxDepthEstimator

        onnx_depth = OnnxDepthEstimator(depth_path, providers=prov)
    if lmk_path is not None:
        from breathvl.perception.landmarks import OnnxLandmarkDetector

        landmark_detectors["onnx"] = OnnxLandmarkDetector(lmk_path, providers=prov)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    latency: dict[str, list[float]] = {}
    per_case: dict[str, CaseScores] = {}
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="perception eval", unit="frame",
                   total=sum(scored_frames(c.labels, frames) for c in cases))
    try:
        for name, case in zip(names, cases, strict=True):
            depth: dict[str, DepthEstimator] = {"shading": ShadingDepthEstimator(case.intrinsics)}
            if onnx_depth is not None:
                depth["onnx"] = onnx_depth
            per_case[name] = evaluate_case(case, depth, landmark_detectors, frames, latency,
                                           on_frame=bar.update if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0

    first = next(iter(per_case.values()))
    report: dict[str, Any] = {
        "depth": {b: summarize_cases({n: s.depth[b] for n, s in per_case.items()}, DEPTH_KEYS)
                  for b in first.depth},
        "landmarks": {b: summarize_cases({n: s.landmarks[b] for n, s in per_case.items()},
                                         LANDMARK_KEYS)
                      for b in first.landmarks},
        "latency_ms": {key: latency_summary(v) for key, v in sorted(latency.items())},
    }
    for m in report["depth"].values():
        cases_m = m["per_case"].values()
        m["frames"] = sum(c["frames"] for c in cases_m)
        m["skipped_frames"] = sum(c["skipped_frames"] for c in cases_m)
    for m in report["landmarks"].values():
        m["frames"] = sum(c["frames"] for c in m["per_case"].values())
        for beta in BETAS:
            key = f"counts_{beta:g}"
            m[key] = {x: sum(c[key][x] for c in m["per_case"].values()) for x in ("tp", "fp", "fn")}
    if onnx_depth is not None:
        report["depth"]["onnx"]["model"] = str(depth_path)
    if "onnx" in report["landmarks"]:
        report["landmarks"]["onnx"]["model"] = str(lmk_path)
        report["landmarks"]["onnx"]["visibility_threshold"] = LANDMARK_THRESHOLD
    report["landmarks"]["lumens"]["named_at"] = "ground-truth pose (upper bound of the tracker)"
    report.update({
        "cases": [str(c.path) for c in cases], "frames_limit": frames,
        "ground_truth_depth": {n: s.ground_truth_depth for n, s in per_case.items()},
        "models": {"depth": None if depth_path is None else str(depth_path),
                   "landmarks": None if lmk_path is None else str(lmk_path)},
        "providers": prov, "wall_s": wall,
    })
    write_metrics(report, out / "perception.json")
    (out / "perception.md").write_text(format_perception(report))
    return report


# -- the tables -----------------------------------------------------------------------
def _f(v: Any) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def _pm(m: Mapping[str, Any], key: str) -> str:
    std = (m.get("std") or {}).get(key)
    return _f(m.get(key)) + ("" if std is None or not math.isfinite(std) else f" ± {std:.3f}")


def _ms(lat: Mapping[str, Any] | None) -> str:
    if not lat:
        return "–"
    return "/".join("–" if lat.get(k) is None else f"{lat[k]:.1f}" for k in ("p50", "p95"))


def format_perception(report: Mapping[str, Any]) -> str:
    """perception.json as Markdown: a depth table and a landmark table (mean ± std over
    cases, frames, latency p50/p95), per-case tables when there are several cases,
    and the notes."""
    cases = [Path(c).name for c in report.get("cases", [])]
    lat = report.get("latency_ms", {})
    limit = report.get("frames_limit")
    lines = ["# Perception backends", "",
             f"{len(cases)} case(s): {', '.join(cases)}"
             + ("" if limit is None else f" (first {limit} frames each)")
             + ". Frames with ground truth (has_gt) only; mean ± std over cases.", "",
             "## Depth (median-scaled z-depth)", "",
             "| Backend | AbsRel ↓ | δ<1.25 ↑ | frames | skipped | latency p50/p95 ms |",
             "|---|---|---|---|---|---|"]
    for b, m in report["depth"].items():
        lines.append(f"| {b} | {_pm(m, 'abs_rel')} | {_pm(m, 'delta1')} | {m['frames']} | "
                     f"{m['skipped_frames']} | {_ms(lat.get(f'depth/{b}'))} |")
    lines += ["", "## Landmarks", "",
              "| Backend | F1@0.1 ↑ | F1@1 ↑ | P@0.1 | R@0.1 | P@1 | R@1 | frames | "
              "latency p50/p95 ms |", "|---|---|---|---|---|---|---|---|---|"]
    for b, m in report["landmarks"].items():
        cells = " | ".join(_pm(m, k) if k.startswith("f1") else _f(m[k])
                           for k in ("f1_0.1", "f1_1", "precision_0.1", "recall_0.1",
                                     "precision_1", "recall_1"))
        lines.append(f"| {b} | {cells} | {m['frames']} | {_ms(lat.get(f'landmarks/{b}'))} |")
    if len(cases) > 1:
        lines += ["", "## Per case", "", "| Case | Backend | AbsRel | δ<1.25 | F1@0.1 | F1@1 |",
                  "|---|---|---|---|---|---|"]
        for c in report["depth"]["shading"]["per_case"]:
            for b, m in report["depth"].items():
                d = m["per_case"][c]
                lines.append(f"| {c} | depth/{b} | {_f(d['abs_rel'])} | {_f(d['delta1'])} | | |")
            for b, m in report["landmarks"].items():
                d = m["per_case"][c]
                lines.append(f"| {c} | landmarks/{b} | | | {_f(d['f1_0.1'])} | {_f(d['f1_1'])} |")
    gt = report.get("ground_truth_depth", {})
    sources = ", ".join(sorted(set(gt.values()))) or "–"
    lines += [
        "", "Notes:", "",
        f"- Depth ground truth: {sources} (z-depth, mm, undistorted pinhole view). Per "
        "frame, over pixels where ground truth and estimate are finite and > 0, the "
        "estimate is scaled by median(gt)/median(pred); AbsRel = mean |s·pred − gt|/gt, "
        "δ<1.25 = share of pixels with max(s·pred/gt, gt/(s·pred)) < 1.25. Frames without "
        "a valid pixel are skipped.",
        "- Landmarks: `lumens` are named after the branches visible from the ground-truth "
        "pose (an upper bound of the tracker's lumens); `onnx` keeps detections with "
        f"visibility > {LANDMARK_THRESHOLD}. F1@β: one-to-one by branch name, a hit within "
        "β·min(H, W) px; micro F1 per case (P, R: precision, recall).",
        "- Latency: wall time per call (`depth/<backend>`: estimate on scored frames; "
        "`landmarks/lumens`: detection and tracking on every frame; `landmarks/onnx`: "
        f"detect on scored frames); total wall time {report.get('wall_s', 0.0):.1f} s.",
        ""]
    return "\n".join(lines)
