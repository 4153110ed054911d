"""The perception backends alone, against a case's ground truth: relative depth,
landmarks and latency (``breathvl perception eval``): this module runs the backends
over the cases and writes the results; the scores are those of
:mod:`breathvl.evaluation.perception_scores`, the tables those of
:mod:`breathvl.evaluation.perception_report`.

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
pinhole view first (:func:`~breathvl.evaluation.perception_scores.to_pinhole`;
nothing to do for distortion-free cameras), then scored by ``abs_rel`` and
``delta1`` after median scaling. Estimates are
scored as z-depth whatever their :class:`~breathvl.perception.base.DepthResponse`
(the shading estimate is about d^0.8 · cos(incidence)^-0.32, so part of its error is
that it is not z-depth): the question answered is how well each backend gives the
depth a network is trained to give.

Landmark backends: ``lumens`` (:class:`~breathvl.perception.lumens.LumenDetector`
over every frame in order, named by :func:`~breathvl.perception.lumen_naming.
assign_branches` after the branches visible from the *ground-truth* pose, the
candidate set of the labels (:func:`~breathvl.evaluation.perception_scores.
lumen_candidates`); the tracker names lumens at
its own estimate and among fewer branches, so this is an upper bound of what the
tracker gets from its lumens; every named lumen is kept, as the tracker does) and
``onnx`` (:class:`~breathvl.perception.landmarks.OnnxLandmarkDetector`) when a model
is given or shipped, keeping detections whose visibility exceeds
``TrackerSettings().landmark_threshold`` (0.5, strictly, as the tracker's
:func:`~breathvl.semantic.consistency.keep_landmarks`). Metrics: F1@β of
:mod:`breathvl.metrics.landmark_metrics` (one-to-one matching by name, a hit within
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

import time
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.io import load_case_map
from breathvl.airway.map import AirwayMap
from breathvl.airway.raycast import z_depth_image
from breathvl.errors import InvalidCase
from breathvl.evaluation.perception_report import format_perception
from breathvl.evaluation.perception_scores import (
    DEPTH_KEYS,
    LANDMARK_KEYS,
    LANDMARK_THRESHOLD,
    depth_case_scores,
    depth_errors,
    keep_confident,
    landmark_case_scores,
    landmark_frame_counts,
    latency_summary,
    lumen_candidates,
    pinhole_map,
    summarize_cases,
    to_pinhole,
)
from breathvl.geometry import Pose
from breathvl.io.case import Case, FrameLabel, read_case
from breathvl.io.video import read_frames
from breathvl.metrics.evaluate import write_metrics
from breathvl.metrics.landmark_metrics import BETAS, LandmarkCounts
from breathvl.perception.base import DepthEstimator, LandmarkDetection, LandmarkDetector
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.lumen_naming import assign_branches
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.shipped import configured_model, shipped_model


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
    return load_case_map(case)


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
        progress: show a progress bar on stderr (breathvl.progress).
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
        from breathvl.progress import progress_bar

        bar = progress_bar(desc="perception eval", unit="frame",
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
