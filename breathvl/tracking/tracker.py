"""The per-session tracker: the geometric loop on every frame, fed by the semantic
loop's proposals exactly as SPEC.md says.

The tracker keeps what every method shares: the session state (pose, last
proposal, motion history, lumen tracks), the semantic loop (each frame is offered
to it and the proposals due are polled), checkpoints and the frame's timing. What a
method does with a frame is its strategy (:mod:`breathvl.tracking.strategy`): the
paper's methods in :mod:`breathvl.tracking.paper_methods`, the navigator in
:mod:`breathvl.tracking.navigator_method`.

Perception and registration are stages behind small interfaces
(:class:`~breathvl.perception.stage.Perception`,
:class:`~breathvl.registration.stage.Registrar`): in process (:func:`local_tracker`)
or remote services (the gateway). The first frame starts from :func:`initial_pose`
(the trachea entrance) or the navigation UI's start hint.
"""

from __future__ import annotations

import hashlib
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import CenterlineTree
from breathvl.errors import BadFrame, InvalidCheckpoint
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.optics import ScopeOptics
from breathvl.perception.base import DepthEstimator, LandmarkDetector, check_frame
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.stage import FovPerception, LocalPerception, Perception
from breathvl.perception.working import WorkingPerception, working_size
from breathvl.registration.stage import LocalRegistrar, Registrar
from breathvl.semantic.context import MotionHistory
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.schedule import SemanticSchedule
from breathvl.tracking.start import StartHint
from breathvl.tracking.strategy import (
    FrameInput,
    FrameUpdate,
    Method,
    SessionState,
    TrackerSettings,
    TrackingContext,
)

__all__ = ["CHECKPOINT_FORMAT", "FrameUpdate", "Tracker", "TrackerSettings", "initial_pose",
           "local_stages", "local_tracker", "root_branch", "tree_digest"]

CHECKPOINT_FORMAT = 2
"""2: the method's own state under ``method_state`` (1 had the navigator's and the
relocalization streak at the top)."""


def tree_digest(tree: CenterlineTree) -> str:
    """A short digest of the tree's branch names, parents and lengths: a checkpoint
    is restored only on the map it was taken on."""
    text = ";".join(f"{b.name}<{b.parent}:{b.length:.6f}" for b in tree)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def root_branch(tree: CenterlineTree) -> str:
    """The branch without a parent (the trachea in a full map)."""
    roots = [b.name for b in tree if b.parent is None]
    return "Trachea" if "Trachea" in roots else roots[0]


def initial_pose(tree: CenterlineTree, depth: float = 0.05) -> Pose:
    """Where every method starts: on the root branch's centerline at insertion depth
    ``depth``, looking along it, image-up towards the patient's anterior (RAS +y;
    LPS −y), no roll. This is how a navigation system is initialized at the
    trachea entrance."""
    root = root_branch(tree)
    pos = tree.point_at_depth(root, depth)
    fwd = tree.tangent_at_depth(root, depth)
    up = np.array([0.0, -1.0, 0.0]) if tree.orientation == "LPS" else np.array([0.0, 1.0, 0.0])
    return Pose.look_at(pos, fwd, up)


class Tracker:
    """One tracking session on one patient's map.

    Args:
        amap: the patient's airway map (the tree for the motion context and the
            consistency check, the mesh for the lumens' lines of sight).
        intrinsics: the scope's camera; frames must have its size.
        method: what to do per frame (see :mod:`breathvl.tracking.methods`).
        perception: frame -> depth, lumens, landmarks.
        registrar: the FAM registration (required by methods that register).
        schedule: the semantic loop (required by methods with ``semantic``).
        start: where the session starts when the navigation UI knows it
            (:class:`~breathvl.tracking.start.StartHint`); None = the method's own
            start (:func:`initial_pose` for the paper's methods). UnknownBranch for
            a branch the map lacks.
    """

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, method: Method,
                 perception: Perception, registrar: Registrar | None = None,
                 schedule: SemanticSchedule | None = None,
                 settings: TrackerSettings | None = None,
                 start: StartHint | None = None) -> None:
        if method.semantic and schedule is None:
            raise ValueError(f"method {method.name} needs a semantic schedule")
        if method.registers and registrar is None:
            raise ValueError(f"method {method.name} needs a registrar")
        self.amap = amap
        self.tree = amap.tree
        self.intrinsics = intrinsics
        self.method = method
        self.settings = settings or TrackerSettings()
        self.perception = perception
        self.registrar = registrar
        self.schedule = schedule
        self.lumens = LumenDetector()
        if start is not None:
            start.check(self.tree)
        self.start = start
        pose = initial_pose(self.tree) if start is None else start.start_pose(self.tree)
        self.context = TrackingContext(amap, intrinsics, self.settings, perception, registrar,
                                       self.lumens, SessionState(pose=pose), start)
        self.strategy = method.new_strategy(self.context)

    @property
    def state(self) -> SessionState:
        """The session state shared with the method's strategy."""
        return self.context.state

    # -- checkpoints ---------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """The session state after the last frame, JSON-ready and without frames:
        pose (4×4 camera-to-CT matrix, mm), the last proposal, the motion history,
        the lumen tracks, the method's own state (the relocalization streak, the
        navigator's belief and hypotheses), the proposals due and not yet used.
        :meth:`restore` on a tracker built with the same map, camera, method and
        settings takes it back exactly: the frames that follow give the same poses as
        without the interruption (with the replay schedule; a live schedule's request
        in flight is lost)."""
        st = self.state
        return {
            "format": CHECKPOINT_FORMAT, "method": self.method.name,
            "tree": tree_digest(self.tree),
            "pose": st.pose.matrix.tolist(),
            "last_proposal": None if st.last_proposal is None else st.last_proposal.to_dict(),
            "history": st.history.state(),
            "lumens": self.lumens.track_state(),
            "method_state": self.strategy.state(),
            "semantic_pending": [] if self.schedule is None else self.schedule.pending(),
        }

    def settled(self) -> bool:
        """Whether :meth:`checkpoint` can be taken now without waiting for the
        semantic backend (an overlapped replay request still running,
        :meth:`~breathvl.tracking.schedule.SemanticSchedule.busy`)."""
        return self.schedule is None or not self.schedule.busy()

    def restore(self, checkpoint: dict[str, Any]) -> None:
        """Continue from :meth:`checkpoint`'s state. Raises InvalidCheckpoint (and
        changes nothing) when it was taken with another format, method or map, or
        is malformed."""
        if not isinstance(checkpoint, dict):
            raise InvalidCheckpoint("a checkpoint is a JSON object")
        if checkpoint.get("format") != CHECKPOINT_FORMAT:
            raise InvalidCheckpoint(f"checkpoint format {checkpoint.get('format')!r}, this "
                                    f"tracker reads {CHECKPOINT_FORMAT}")
        if checkpoint.get("method") != self.method.name:
            raise InvalidCheckpoint(f"the checkpoint is of method {checkpoint.get('method')!r}, "
                                    f"this tracker runs {self.method.name}")
        if checkpoint.get("tree") != tree_digest(self.tree):
            raise InvalidCheckpoint("the checkpoint was taken on another airway map")
        try:
            pose = Pose.from_matrix(np.asarray(checkpoint["pose"], dtype=np.float64))
            last = checkpoint["last_proposal"]
            last_proposal = None if last is None else SemanticProposal.from_dict(last)
            history = MotionHistory(self.state.history.size, self.state.history.min_frames)
            history.restore(checkpoint["history"])
            LumenDetector().restore_tracks(checkpoint["lumens"])  # validates
            pending = list(checkpoint["semantic_pending"])
            for p in pending:
                SemanticProposal.from_dict(p["proposal"])  # validates
            method_state = checkpoint["method_state"]
        except (KeyError, TypeError, ValueError) as e:
            raise InvalidCheckpoint(f"malformed checkpoint: {e!r}") from None
        # the last check: it changes nothing when it raises
        self.strategy.restore(method_state)
        if self.schedule is not None:
            self.schedule.restore_pending(pending)
        self.lumens.restore_tracks(checkpoint["lumens"])
        self.context.state = SessionState(pose=pose, last_proposal=last_proposal,
                                          history=history)

    # -- the loop ----------------------------------------------------------------
    def process(self, frame: NDArray[np.uint8], index: int, timestamp: float) -> FrameUpdate:
        """Track one frame: (H, W, 3) uint8 RGB at the camera's size, or already
        reduced to its working size (:func:`breathvl.perception.working.working_size`:
        what the stack's gateway decodes a large JPEG to, for perception stages that
        take it as it is). Raises BadFrame (and changes nothing) for an unusable frame."""
        t_frame = time.perf_counter()
        k = self.intrinsics
        frame = check_frame(frame)
        if frame.shape[:2] != (k.height, k.width) and \
                frame.shape[:2] != working_size(k.width, k.height)[::-1]:
            raise BadFrame(f"frame is {frame.shape[1]}x{frame.shape[0]} px but the camera is "
                           f"{k.width}x{k.height} px")
        timing: dict[str, float] = {}
        offer_first = self.strategy.offers_first
        if offer_first:
            self._offer(frame, index, timing)
        proposal = self.schedule.poll(index) if self.schedule is not None else None
        if proposal is not None:
            self.state.last_proposal = proposal
        update = self.strategy.track(FrameInput(frame, index, timestamp, t_frame, timing),
                                     proposal)
        if not offer_first:
            self._offer(frame, index, timing)  # not in timing["frame"]
        return update

    def _offer(self, frame: NDArray[np.uint8], index: int, timing: dict[str, float]) -> None:
        """Offer the frame to the semantic loop; ``timing["semantic"]`` is set only
        on frames the loop took (in replay: the backend's time on this frame)."""
        if self.schedule is None:
            return
        t_sem = time.perf_counter()
        context = self.state.history.context() if self.settings.use_motion_context else None
        if self.schedule.submit(frame, index, context):
            timing["semantic"] = (time.perf_counter() - t_sem) * 1000.0

    def close(self) -> None:
        if self.schedule is not None:
            self.schedule.close()


def local_stages(amap: AirwayMap, intrinsics: Intrinsics, method: Method,
                 depth_estimator: DepthEstimator,
                 landmark_detector: LandmarkDetector | None = None,
                 settings: TrackerSettings | None = None, render_threads: int = 1,
                 working_resolution: bool = False, optics: ScopeOptics | None = None
                 ) -> tuple[Perception, Registrar | None]:
    """The perception and registration stages of a tracker that runs them in this
    process (:func:`local_tracker`; the stack's gateway when it co-locates them):
    the registration as ``method`` registers with ``settings``, its render calls
    split over ``render_threads`` threads (the same depth maps, sooner on several
    cores); None for a method that does not register. With ``working_resolution``
    perception runs at the camera's working resolution
    (:class:`~breathvl.perception.working.WorkingPerception`): ``depth_estimator``
    and ``landmark_detector`` are then those of the working camera. With a real
    scope's ``optics`` (frames already cropped to the camera), the lumens are those of
    :meth:`LumenDetector.for_scope`, landmarks outside the field of view are dropped
    and registration compares depth inside it only."""
    settings = settings or TrackerSettings()
    fov = None
    if optics is not None:
        fov = optics.fov_mask(intrinsics.width, intrinsics.height)
    registrar = None
    if method.registers:
        weights, options = method.registration(settings)
        registrar = LocalRegistrar(amap, intrinsics, weights, options, threads=render_threads,
                                   fov=fov)
    lumens = None
    if optics is not None:
        lumens = LumenDetector.for_scope(optics, (intrinsics.width, intrinsics.height))
    perception: Perception = LocalPerception(depth_estimator, landmark_detector, lumens)
    if working_resolution:
        perception = WorkingPerception(perception, intrinsics)
    if fov is not None:
        perception = FovPerception(perception, fov)
    return perception, registrar


def local_tracker(amap: AirwayMap, intrinsics: Intrinsics, method: Method,
                  depth_estimator: DepthEstimator, schedule: SemanticSchedule | None = None,
                  landmark_detector: LandmarkDetector | None = None,
                  settings: TrackerSettings | None = None,
                  start: StartHint | None = None, render_threads: int = 1,
                  working_resolution: bool = False,
                  optics: ScopeOptics | None = None) -> Tracker:
    """A tracker whose perception and registration run in this process
    (:func:`local_stages`), with the semantic loop ``schedule``."""
    settings = settings or TrackerSettings()
    perception, registrar = local_stages(amap, intrinsics, method, depth_estimator,
                                         landmark_detector, settings, render_threads,
                                         working_resolution, optics)
    return Tracker(amap, intrinsics, method, perception,
                   registrar=registrar, schedule=schedule, settings=settings, start=start)
