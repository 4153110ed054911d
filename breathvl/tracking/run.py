"""Tracking a recorded case folder end to end: the ``breathvl track`` command.

Reads only what a live system would have: ``camera.json``, the map
(``airway.ply`` + ``centerline.json``) and ``video.mp4``. Ground truth
(``poses_gt.tum``, ``labels.jsonl``) is read afterwards, by the evaluation only,
when it is there. Frame timestamps are ``index / fps``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from breathvl.airway.io import load_map
from breathvl.errors import InvalidCase
from breathvl.io.case import (
    FrameEstimate,
    count_tracking_states,
    read_scope,
    write_result,
)
from breathvl.io.video import count_frames, read_frames
from breathvl.metrics.summary import summarize_values
from breathvl.perception.base import DepthEstimator, LandmarkDetector
from breathvl.perception.depth import make_depth_estimator
from breathvl.perception.shipped import resolve_landmark_model
from breathvl.perception.working import WorkingCamera
from breathvl.semantic.backend import SemanticBackend
from breathvl.semantic.working import WorkingBackend
from breathvl.tracking.methods import (
    DEFAULT_METHOD,
    Method,
    get_method,
    scope_backend_options,
    semantic_backend_options,
)
from breathvl.tracking.schedule import (
    LiveSchedule,
    ReplaySchedule,
    SemanticSchedule,
    frames_spanned,
)
from breathvl.tracking.start import StartHint
from breathvl.tracking.tracker import FrameUpdate, Tracker, TrackerSettings, local_tracker
from breathvl_wire.records import frame_record


@dataclass(frozen=True)
class TrackOptions:
    """How to track a case.

    Attributes:
        method: a name of :data:`breathvl.tracking.methods.METHODS`.
        live: the semantic loop in its own thread (not reproducible); default replay.
        every, delay: replay schedule in frames; None = the paper's 240 ms at the
            case's fps (``semantic-only`` defaults to every frame, no delay, so
            that every frame gets its own proposal).
        backend: semantic backend name.
        backend_options: passed to the backend's constructor (for ``semantic-only``
            with the atlas and no options: ``AtlasSettings.for_self_context()``,
            :func:`~breathvl.tracking.methods.semantic_backend_options`).
        depth_backend, depth_model: depth estimator (``auto``, ``shading`` or ``onnx``
            + file; :func:`breathvl.perception.shipped.resolve_depth`).
        landmark_model: optional ONNX landmark model file, or ``shipped``.
        providers: onnxruntime execution providers.
        settings: tracker settings, the registration's (optimizer, budget, grid,
            rolls: ``settings.registration``) among them.
        frames: track only the first N frames (None = all).
        start: where the scope is at the first frame, when known
            (:class:`~breathvl.tracking.start.StartHint`); None = the method's own
            start. UnknownBranch for a branch the case's map lacks.
        render_threads: threads per registration render call (the depth maps are the
            same for any number; 2 fills this project's 2-core machines).
    """

    method: str = DEFAULT_METHOD
    live: bool = False
    every: int | None = None
    delay: int | None = None
    backend: str = "atlas"
    backend_options: dict[str, Any] = field(default_factory=dict)
    depth_backend: str = "auto"
    depth_model: str | None = None
    landmark_model: str | None = None
    providers: list[str] | None = None
    settings: TrackerSettings = field(default_factory=TrackerSettings)
    frames: int | None = None
    start: StartHint | None = None
    render_threads: int = 2


@dataclass(frozen=True)
class TrackSummary:
    """What ``track_case`` did: counts and per-stage timing (ms) percentiles.

    ``tracking_states`` counts the frames per tracking state (every state of
    :data:`~breathvl.io.case.TRACKING_STATES`, 0 included), None when the method
    does not estimate it.
    """

    method: str
    frames: int
    semantic_valid: int
    proposals: int
    held: int
    timing_ms: dict[str, dict[str, float]]
    fps: float
    wall_s: float
    metrics: dict[str, Any] | None
    tracking_states: dict[str, int] | None = None

    def describe(self) -> list[str]:
        """What ``breathvl track`` prints before the metrics table: the counts and
        the throughput, the frames per tracking state (when the method says it),
        then each stage's timing p50/p95 (ms)."""
        stages = ", ".join(f"{k} {v['p50']:.1f}/{v['p95']:.1f}" for k, v in self.timing_ms.items())
        lines = [f"{self.method}: {self.frames} frames at {self.fps:.1f} frames/s; semantic "
                 f"init on {self.semantic_valid} of {self.proposals} proposals; {self.held} held"]
        if self.tracking_states is not None:
            lines.append("frames per tracking state: " + ", ".join(
                f"{k} {v}" for k, v in self.tracking_states.items()))
        return [*lines, f"timing ms p50/p95: {stages}"]


TIMING_STATS = ("p50", "p95", "mean")
"""The statistics of each stage's timing in ``track.json`` (nan when the stage never ran)."""


def semantic_schedule(backend: SemanticBackend, method: Method, fps: float, live: bool,
                      every: int | None = None, delay: int | None = None,
                      overlap: bool = False) -> SemanticSchedule:
    """The semantic loop of a session: live (a worker thread, latest frame wins, at
    most one request per the method's ``semantic_interval_s``) or replay every
    ``every`` frames with ``delay`` frames of lag; None = the method's interval and
    latency at ``fps`` (the paper's 240 ms for its methods; ``semantic-only``: every
    frame, no lag, so that every frame gets its own proposal). ``overlap``: a replay
    schedule's backend runs while the next frames are tracked (the same proposals,
    :class:`ReplaySchedule`), for a backend in another process."""
    if live:
        return LiveSchedule(backend, min_interval_s=method.semantic_interval_s)
    default_every = 1 if not method.registers else frames_spanned(method.semantic_interval_s, fps)
    default_delay = 0 if not method.registers else frames_spanned(method.semantic_latency_s, fps)
    return ReplaySchedule(backend, every=every if every is not None else default_every,
                          delay=delay if delay is not None else default_delay, overlap=overlap)


def build_tracker(case_dir: Path, options: TrackOptions) -> tuple[Tracker, float]:
    """The tracker for a case folder (map, camera, method, backends) and its fps.

    A camera.json with a real scope's optics (``breathvl camera calibrate``) gives a
    tracker for the cropped frames, with the field of view and the real-scope lumen
    detector (:func:`~breathvl.tracking.tracker.local_tracker`); :func:`track_case`
    crops the video's frames."""
    method = get_method(options.method)
    intrinsics, fps, optics = read_scope(case_dir / "camera.json")
    amap = load_map(case_dir / "airway.ply", case_dir / "centerline.json", validate=False)
    # perception and the slow loop at the working resolution, with the working
    # camera (:mod:`breathvl.perception.working`; a 200x200 case is used as it is)
    wcam = WorkingCamera.of(intrinsics)
    factor, working = wcam.factor, wcam.working
    depth: DepthEstimator = make_depth_estimator(
        options.depth_backend, working, options.depth_model, options.providers,
        vignetting=optics.vignetting if optics is not None else None,
        vignetting_size=(intrinsics.width, intrinsics.height))
    landmarks: LandmarkDetector | None = None
    landmark_model = resolve_landmark_model(options.landmark_model)
    if landmark_model is not None:
        from breathvl.perception.landmarks import OnnxLandmarkDetector

        landmarks = OnnxLandmarkDetector(landmark_model, providers=options.providers)
    schedule: SemanticSchedule | None = None
    if method.semantic:
        from breathvl.semantic.backend import make_backend

        backend_options = semantic_backend_options(options.backend, method.self_context,
                                                   options.backend_options)
        if optics is not None:
            backend_options = scope_backend_options(options.backend, backend_options, optics,
                                                    intrinsics, working)
        backend = WorkingBackend(make_backend(options.backend, amap, working,
                                              **backend_options), factor)
        schedule = semantic_schedule(backend, method, fps, options.live, options.every,
                                     options.delay)
    tracker = local_tracker(amap, intrinsics, method, depth, schedule=schedule,
                            landmark_detector=landmarks, settings=options.settings,
                            start=options.start, render_threads=options.render_threads,
                            working_resolution=True, optics=optics)
    return tracker, fps


def frame_estimate(u: FrameUpdate) -> FrameEstimate:
    """The ``frames.jsonl`` record of one tracked frame
    (:func:`breathvl_wire.records.frame_record`, which the gateway's recordings and
    the client use too; ``tracking_state``, ``confidence``, ``position_spread_mm``
    null when ``u.quality`` is None)."""
    return FrameEstimate.model_validate(frame_record(
        t=u.timestamp, frame=u.frame, branch=u.branch, insertion_depth=u.insertion_depth,
        landmarks=u.landmarks, semantic_valid=u.semantic_valid, status=str(u.status),
        cost=u.cost, timing_ms=u.timing_ms,
        proposal=None if u.proposal is None else u.proposal.to_dict(),
        quality=None if u.quality is None else u.quality.to_dict()))


def track_case(case_dir: str | Path, out_dir: str | Path,
               options: TrackOptions | None = None, progress: bool = False,
               on_frame: Callable[[int, int], None] | None = None) -> TrackSummary:
    """Track the case at ``case_dir`` and write ``poses.tum``, ``frames.jsonl`` (and
    ``metrics.json`` when the case has ground truth) into ``out_dir``.

    ``on_frame(done, total)`` is called after every frame with the frames tracked so
    far and the total expected (the container's frame count, or ``options.frames``).
    """
    options = options or TrackOptions()
    case = Path(case_dir)
    if not case.is_dir():
        raise InvalidCase(f"case folder {case} does not exist")
    tracker, fps = build_tracker(case, options)
    _, _, optics = read_scope(case / "camera.json")
    updates: list[FrameUpdate] = []
    t0 = time.perf_counter()
    try:
        frames = read_frames(case / "video.mp4")
        if optics is not None:
            frames = (optics.cropped(f) for f in frames)
        total = count_frames(case / "video.mp4")
        if options.frames is not None:
            total = min(total, options.frames) if total > 0 else options.frames
        bar = None
        if progress:
            from breathvl.progress import progress_bar

            bar = progress_bar(desc=f"track {options.method}", unit="frame",
                               total=options.frames)
        for i, frame in enumerate(frames):
            if options.frames is not None and i >= options.frames:
                break
            updates.append(tracker.process(frame, i, i / fps))
            if bar is not None:
                bar.update(1)
            if on_frame is not None:
                on_frame(len(updates), max(total, len(updates)))
        if bar is not None:
            bar.close()
    finally:
        tracker.close()
    wall = time.perf_counter() - t0
    if not updates:
        raise InvalidCase(f"{case / 'video.mp4'} has no frames")
    out = Path(out_dir)
    records = [frame_estimate(u) for u in updates]
    write_result(out, [u.timestamp for u in updates], [u.pose for u in updates], records)
    stages: dict[str, list[float]] = {}
    for u in updates:
        for k, v in u.timing_ms.items():
            stages.setdefault(k, []).append(v)
    latencies = list(getattr(tracker.schedule, "latencies_ms", []))
    if latencies:
        stages["semantic"] = latencies
    metrics = None
    if (case / "poses_gt.tum").exists() and (case / "labels.jsonl").exists():
        from breathvl.metrics.evaluate import evaluate_folders

        metrics = evaluate_folders(case, out)
    summary = TrackSummary(
        method=options.method, frames=len(updates),
        semantic_valid=sum(u.semantic_valid for u in updates),
        proposals=sum(u.proposal is not None for u in updates),
        held=sum(u.status.held for u in updates),
        timing_ms={k: summarize_values(v, TIMING_STATS, empty=float("nan"))
                   for k, v in stages.items()},
        fps=len(updates) / wall, wall_s=wall, metrics=metrics,
        tracking_states=count_tracking_states(records))
    (out / "track.json").write_text(json.dumps(
        {k: v for k, v in asdict(summary).items() if k != "metrics"}, indent=2) + "\n")
    return summary
