"""The per-session tracker: the geometric loop on every frame, fed by the semantic
loop's proposals exactly as SPEC.md says.

For frame t:

1. perception: relative depth from the frame; lumens, tracked over frames; the
   anatomical landmark detector when one is configured.
2. initial pose ``s_t^0``: the semantic pose (the centerline point at the
   proposal's insertion depth along its branch, rotation of ``s_{t-1}``) when a
   proposal arrived since the last frame and passes the consistency check
   (δ_t = 1), else ``s_{t-1}``. A proposal that fails only the reachability check
   is still used when the previous one agreed with it (relocalization, see
   :meth:`Tracker._relocalize`).
3. landmarks for ``L_lmk``: model landmarks kept where visibility × consistency
   with the proposal > 0.5; lumens mapped to the branches that lie ahead of
   ``s_t^0`` (the children and grandchildren of its branch, projected at ``s_t^0``,
   matched one-to-one).
4. registration: the FAM cost minimized from ``s_t^0``; on semantic frames and the
   first frame, the start's roll is first re-chosen by the cost
   (:func:`breathvl.registration.stage.reorient_start`).

Perception and registration are stages behind small interfaces
(:class:`~breathvl.perception.stage.Perception`,
:class:`~breathvl.registration.stage.Registrar`): in process (:func:`local_tracker`)
or remote services (the gateway). The session state (pose, motion history, lumen
tracks, pending proposal) stays here.
5. the motion history is updated with the branch of ``s_t`` (the tracker's own
   estimate, never ground truth) and the frame is offered to the semantic loop.

A frame whose depth estimate has no structure (wall contact, a white-out, a black
frame) is not registered: the pose is held and the frame's status says so
(``held:no-structure``); so is a frame whose remote perception or registration
did not answer (``held:perception-unavailable``, ``held:registration-unavailable``).
The first frame starts from :func:`initial_pose` (the trachea entrance).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap, VisibleLandmark
from breathvl.airway.tree import CenterlineTree
from breathvl.errors import BadFrame, InvalidCheckpoint, StageUnavailable
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.optics import ScopeOptics
from breathvl.perception.base import (
    DepthEstimator,
    LandmarkDetection,
    LandmarkDetector,
    check_frame,
)
from breathvl.perception.lumen_naming import assign_branches
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.stage import FovPerception, LocalPerception, Perception
from breathvl.perception.working import WorkingPerception, working_size
from breathvl.registration.cost import CostWeights
from breathvl.registration.options import DEFAULT_REGISTRATION, RegistrationOptions
from breathvl.registration.stage import LocalRegistrar, Registrar
from breathvl.semantic.consistency import (
    REASON_UNREACHABLE,
    check_consistency,
    keep_landmarks,
    landmark_consistency_mask,
    semantic_initial_pose,
)
from breathvl.semantic.context import MotionContext, MotionHistory
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.methods import Method
from breathvl.tracking.navigator import Navigator, NavigatorSettings
from breathvl.tracking.quality import TrackingQuality
from breathvl.tracking.schedule import SemanticSchedule
from breathvl.tracking.start import StartHint
from breathvl.tracking.status import NO_STRUCTURE, OK, SEMANTIC_ONLY, FrameStatus

CHECKPOINT_FORMAT = 1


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


@dataclass(frozen=True)
class TrackerSettings:
    """Tunable parts of the tracker.

    Attributes:
        min_confidence: a proposal below this confidence is not used.
        max_hops: a proposal's branch must be this close (tree edges) to the motion
            context's current branch.
        landmark_threshold: keep a model landmark when visibility × c_i exceeds it.
        landmark_match_px: c_i = 1 when the proposal reports the same landmark
            within this many pixels (scaled with the frame's min(H, W) / 200).
        lumen_generations: lumens are mapped onto branches at most this many
            generations below the initial pose's branch.
        min_structure: a depth estimate whose log-depth standard deviation is below
            this has no structure; the frame is held, not registered.
        use_motion_context: give the semantic backend the motion context (off for
            the ablation).
        relocalize_after: accept a proposal that fails only the reachability check
            when this many consecutive confident proposals agree on where the scope
            is (0 = never; see :meth:`Tracker._relocalize`).
        registration: the optimizer, its budget, the depth grid's width and the
            reorientation's rolls (on frames that start from a semantic pose, and
            the first frame; ``reorient_rolls`` 0 = off).
        navigator: the ``navigator`` method's hypotheses, belief and ablation
            switches (unused by the paper's methods).
    """

    min_confidence: float = 0.5
    max_hops: int = 2
    landmark_threshold: float = 0.5
    landmark_match_px: float = 30.0
    lumen_generations: int = 2
    min_structure: float = 0.08
    use_motion_context: bool = True
    relocalize_after: int = 2
    registration: RegistrationOptions = DEFAULT_REGISTRATION
    navigator: NavigatorSettings = field(default_factory=NavigatorSettings)


@dataclass(frozen=True)
class FrameUpdate:
    """What the tracker says about one frame.

    Attributes:
        frame, timestamp: index and capture time (s) of the frame.
        pose: camera-to-CT pose, mm.
        branch, insertion_depth: where ``pose`` is on the airway tree.
        semantic_valid: δ_t: the frame started from a semantic pose.
        cost: FAM cost at ``pose`` (None when not registered).
        timing_ms: wall time per stage (``perception``, ``registration``,
            ``semantic`` on frames the semantic loop took, ``frame``).
        status: registered (``ok``), held (``held:<why>``) or ``semantic-only``.
        landmarks: the landmarks used by ``L_lmk`` (frame pixels).
        proposal: the proposal that arrived for this frame, if any.
        quality: tracking state, confidence and hypothesis spread, from methods
            that estimate them (:mod:`breathvl.tracking.quality`); None otherwise.
    """

    frame: int
    timestamp: float
    pose: Pose
    branch: str | None
    insertion_depth: float | None
    semantic_valid: bool
    cost: float | None
    timing_ms: dict[str, float]
    status: FrameStatus
    landmarks: tuple[LandmarkDetection, ...] = ()
    proposal: SemanticProposal | None = None
    quality: TrackingQuality | None = None


@dataclass
class _State:
    pose: Pose
    last_proposal: SemanticProposal | None = None
    history: MotionHistory = field(default_factory=MotionHistory)
    unreachable: list[str] = field(default_factory=list)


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
        self.state = _State(pose=initial_pose(self.tree) if start is None
                            else start.start_pose(self.tree))
        self.navigator: Navigator | None = None
        if method.navigates:
            if registrar is None:
                raise ValueError(f"method {method.name} needs a registrar")
            self.navigator = Navigator(amap, intrinsics, self.state.pose,
                                       self.settings.navigator, known_start=start is not None)

    # -- checkpoints ---------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """The session state after the last frame, JSON-ready and without frames:
        pose (4×4 camera-to-CT matrix, mm), the last proposal, the motion history,
        the relocalization streak, the lumen tracks, the navigator's belief and
        hypotheses, the proposals due and not yet used. :meth:`restore` on a tracker
        built with the same map, camera, method and settings takes it back exactly:
        the frames that follow give the same poses as without the interruption
        (with the replay schedule; a live schedule's request in flight is lost)."""
        st = self.state
        return {
            "format": CHECKPOINT_FORMAT, "method": self.method.name,
            "tree": tree_digest(self.tree),
            "pose": st.pose.matrix.tolist(),
            "last_proposal": None if st.last_proposal is None else st.last_proposal.to_dict(),
            "history": st.history.state(), "unreachable": list(st.unreachable),
            "lumens": self.lumens.track_state(),
            "navigator": None if self.navigator is None else self.navigator.state(),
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
        if (checkpoint.get("navigator") is None) != (self.navigator is None):
            raise InvalidCheckpoint("the checkpoint's navigator state does not fit the method")
        try:
            pose = Pose.from_matrix(np.asarray(checkpoint["pose"], dtype=np.float64))
            last = checkpoint["last_proposal"]
            last_proposal = None if last is None else SemanticProposal.from_dict(last)
            history = MotionHistory(self.state.history.size, self.state.history.min_frames)
            history.restore(checkpoint["history"])
            unreachable = [str(b) for b in checkpoint["unreachable"]]
            LumenDetector().restore_tracks(checkpoint["lumens"])  # validates
            pending = list(checkpoint["semantic_pending"])
            for p in pending:
                SemanticProposal.from_dict(p["proposal"])  # validates
        except (KeyError, TypeError, ValueError) as e:
            raise InvalidCheckpoint(f"malformed checkpoint: {e!r}") from None
        if self.navigator is not None:  # the last check: it changes nothing when it raises
            self.navigator.restore(checkpoint["navigator"])
        if self.schedule is not None:
            self.schedule.restore_pending(pending)
        self.lumens.restore_tracks(checkpoint["lumens"])
        self.state = _State(pose=pose, last_proposal=last_proposal, history=history,
                            unreachable=unreachable)

    # -- helpers -----------------------------------------------------------------
    def _where(self, pose: Pose) -> tuple[str, float]:
        names, depth = self.tree.locate(pose.position[None, :])
        return names[0], float(depth[0])

    def _lumen_candidates(self, pose: Pose) -> list[VisibleLandmark]:
        branch, _ = self._where(pose)
        ahead = set()
        frontier = [branch]
        for _ in range(self.settings.lumen_generations):
            frontier = [c for b in frontier for c in self.tree.children(b)]
            ahead.update(frontier)
        if not ahead:
            return []
        exclude = {b.name for b in self.tree} - ahead
        return self.amap.visible_branches(pose, self.intrinsics, exclude=exclude)

    def _relocalize(self, proposal: SemanticProposal, reason: str) -> bool:
        """Accept an unreachable proposal once ``relocalize_after`` consecutive
        confident proposals agree on it (within one tree edge of each other): the
        motion context itself comes from the tracker's estimates, and a lost tracker
        must not lock out the proposals that would bring it back."""
        n = self.settings.relocalize_after
        streak = self.state.unreachable
        if n <= 0 or reason != REASON_UNREACHABLE or proposal.branch is None:
            streak.clear()
            return False
        streak.append(proposal.branch)
        del streak[:-n]
        if len(streak) < n:
            return False
        agree = all(len(self.tree.path_between(a, proposal.branch)) <= 2 for a in streak)
        if agree:
            streak.clear()
        return agree

    def _context_for_backend(self) -> MotionContext | None:
        return self.state.history.context() if self.settings.use_motion_context else None

    def _has_structure(self, depth: NDArray[np.float32]) -> bool:
        return float(np.log(np.maximum(depth, 1e-6)).std()) >= self.settings.min_structure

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
        s = self.settings
        state = self.state
        timing: dict[str, float] = {}

        # semantic-only: the frame's own proposal is the estimate (no lag when the
        # schedule's delay is 0), so the frame is offered first
        offer_first = not self.method.registers
        if offer_first:
            self._offer(frame, index, timing)
        proposal = self.schedule.poll(index) if self.schedule is not None else None
        if self.navigator is not None:
            if proposal is not None:
                state.last_proposal = proposal
            return self._navigate(frame, index, timestamp, proposal, timing, t_frame)
        semantic_valid = False
        start = state.pose
        context = state.history.context()
        if proposal is not None:
            state.last_proposal = proposal
            verdict = check_consistency(proposal, context, self.tree,
                                        min_confidence=s.min_confidence, max_hops=s.max_hops)
            if verdict.valid or self._relocalize(proposal, verdict.reason):
                start = semantic_initial_pose(self.tree, proposal, state.pose)
                semantic_valid = True
        if not self.method.registers:
            update = self._semantic_only(index, timestamp, start, semantic_valid, proposal,
                                         timing, t_frame)
        else:
            update = self._register(frame, index, timestamp, start, semantic_valid, proposal,
                                    timing, t_frame)
        state.pose = update.pose
        if update.branch is not None:
            state.history.update(update.branch)
        if not offer_first:
            self._offer(frame, index, timing)
        return replace(update, timing_ms=timing)

    def _navigate(self, frame: NDArray[np.uint8], index: int, timestamp: float,
                  proposal: SemanticProposal | None, timing: dict[str, float],
                  t_frame: float) -> FrameUpdate:
        """One frame of the ``navigator`` method (:mod:`breathvl.tracking.navigator`):
        the proposal re-weights the place belief, the hypotheses are costed and
        refined, the motion context comes from the belief."""
        nav = self.navigator
        assert nav is not None and self.registrar is not None
        state = self.state
        t0 = time.perf_counter()
        used = proposal if proposal is not None and proposal.branch is not None else None
        status = OK
        try:
            percept = self.perception.perceive(frame)
        except StageUnavailable as e:
            percept = None
            status = FrameStatus.stage_unavailable(e.stage)
        lumens = []
        if percept is not None:
            k = self.intrinsics  # lumens are in the camera's pixels
            lumens = self.lumens.track(percept.lumens, (k.height, k.width))
        timing["perception"] = (time.perf_counter() - t0) * 1000.0
        t1 = time.perf_counter()
        cost: float | None = None
        if percept is not None and not self._has_structure(percept.depth):
            status = NO_STRUCTURE
        if status == OK:
            assert percept is not None
            try:
                step = nav.step(self.registrar, percept.depth, percept.response, (), used,
                                lumens)
                pose, cost, quality = step.pose, step.cost, step.quality
            except StageUnavailable as e:
                status = FrameStatus.stage_unavailable(e.stage)
        if status != OK:
            if used is not None and nav.settings.use_belief:
                nav.belief.observe_proposal(used)
            quality = nav.hold()
            pose = state.pose
        timing["registration"] = (time.perf_counter() - t1) * 1000.0
        state.pose = pose
        state.history.update(nav.branch())
        branch, p = self._where(pose)
        timing["frame"] = (time.perf_counter() - t_frame) * 1000.0
        self._offer(frame, index, timing)  # as the paper's methods: not in "frame"
        return FrameUpdate(index, timestamp, pose, branch, p, used is not None, cost,
                           timing, status, (), proposal, quality)

    def _offer(self, frame: NDArray[np.uint8], index: int, timing: dict[str, float]) -> None:
        """Offer the frame to the semantic loop; ``timing["semantic"]`` is set only
        on frames the loop took (in replay: the backend's time on this frame)."""
        if self.schedule is None:
            return
        t_sem = time.perf_counter()
        if self.schedule.submit(frame, index, self._context_for_backend()):
            timing["semantic"] = (time.perf_counter() - t_sem) * 1000.0

    def _semantic_only(self, index: int, timestamp: float, start: Pose, semantic_valid: bool,
                       proposal: SemanticProposal | None, timing: dict[str, float],
                       t_frame: float) -> FrameUpdate:
        last = self.state.last_proposal
        if last is not None and last.branch is not None and last.branch in self.tree:
            branch, depth = last.branch, float(np.clip(last.insertion_depth, 0.0, 1.0))
        else:
            branch, depth = self._where(start)
        timing["frame"] = (time.perf_counter() - t_frame) * 1000.0
        return FrameUpdate(index, timestamp, start, branch, depth, semantic_valid, None, timing,
                           SEMANTIC_ONLY, (), proposal)

    def _register(self, frame: NDArray[np.uint8], index: int, timestamp: float, start: Pose,
                  semantic_valid: bool, proposal: SemanticProposal | None,
                  timing: dict[str, float], t_frame: float) -> FrameUpdate:
        assert self.registrar is not None
        s = self.settings
        t0 = time.perf_counter()
        try:
            percept = self.perception.perceive(frame)
        except StageUnavailable as e:
            return self._held(index, timestamp, start, semantic_valid, proposal, timing,
                              t_frame, FrameStatus.stage_unavailable(e.stage), ())
        k = self.intrinsics  # lumens and landmarks are in the camera's pixels
        lumens = self.lumens.track(percept.lumens, (k.height, k.width))
        detections: list[LandmarkDetection] = []
        if percept.landmarks:
            scale = min(k.height, k.width) / 200.0
            mask = landmark_consistency_mask(list(percept.landmarks), self.state.last_proposal,
                                             max_distance_px=s.landmark_match_px * scale)
            detections.extend(keep_landmarks(list(percept.landmarks), mask,
                                             threshold=s.landmark_threshold))
        named = {d.name for d in detections}
        candidates = [c for c in self._lumen_candidates(start) if c.name not in named]
        if candidates and lumens:
            detections.extend(assign_branches(lumens, candidates, (k.width, k.height)))
        timing["perception"] = (time.perf_counter() - t0) * 1000.0

        if not self._has_structure(percept.depth):
            timing["registration"] = 0.0
            return self._held(index, timestamp, start, semantic_valid, proposal, timing,
                              t_frame, NO_STRUCTURE, tuple(detections))

        t1 = time.perf_counter()
        reorient = (semantic_valid or index == 0) and s.registration.reorients
        try:
            result = self.registrar.register(percept.depth, percept.response, detections, start,
                                             reorient)
        except StageUnavailable as e:
            timing["registration"] = (time.perf_counter() - t1) * 1000.0
            return self._held(index, timestamp, start, semantic_valid, proposal, timing,
                              t_frame, FrameStatus.stage_unavailable(e.stage),
                              tuple(detections))
        timing["registration"] = (time.perf_counter() - t1) * 1000.0
        branch, p = self._where(result.pose)
        timing["frame"] = (time.perf_counter() - t_frame) * 1000.0
        return FrameUpdate(index, timestamp, result.pose, branch, p, semantic_valid, result.cost,
                           timing, OK, result.landmarks, proposal)

    def _held(self, index: int, timestamp: float, start: Pose, semantic_valid: bool,
              proposal: SemanticProposal | None, timing: dict[str, float], t_frame: float,
              status: FrameStatus, landmarks: tuple[LandmarkDetection, ...]) -> FrameUpdate:
        """The update of a frame that was not registered: the pose stays ``start``."""
        branch, p = self._where(start)
        timing["frame"] = (time.perf_counter() - t_frame) * 1000.0
        return FrameUpdate(index, timestamp, start, branch, p, semantic_valid, None, timing,
                           status, landmarks, proposal)

    def close(self) -> None:
        if self.schedule is not None:
            self.schedule.close()


def registration_for(method: Method, settings: TrackerSettings
                     ) -> tuple[CostWeights, RegistrationOptions]:
    """The cost weights and registration options a method registers with: the
    method's weights and ``settings.registration``; for the navigator its own
    weights when set (``settings.navigator.weights``, the cost ablation) and its
    depth grid width (``settings.navigator.render_width``). The one place of this
    rule: the in-process tracker and the gateway's remote registrar use it."""
    assert method.weights is not None, f"method {method.name} registers without weights"
    if not method.navigates:
        return method.weights, settings.registration
    nav = settings.navigator
    return (nav.weights if nav.weights is not None else method.weights,
            replace(settings.registration, render_width=nav.render_width))


def local_tracker(amap: AirwayMap, intrinsics: Intrinsics, method: Method,
                  depth_estimator: DepthEstimator, schedule: SemanticSchedule | None = None,
                  landmark_detector: LandmarkDetector | None = None,
                  settings: TrackerSettings | None = None,
                  start: StartHint | None = None, render_threads: int = 1,
                  working_resolution: bool = False,
                  optics: ScopeOptics | None = None) -> Tracker:
    """A tracker whose perception and registration run in this process; the
    registration as ``settings.registration`` says, its render calls split over
    ``render_threads`` threads (the same depth maps, sooner on several cores).
    With ``working_resolution`` perception runs at the camera's working resolution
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
        weights, options = registration_for(method, settings)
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
    return Tracker(amap, intrinsics, method, perception,
                   registrar=registrar, schedule=schedule, settings=settings, start=start)
