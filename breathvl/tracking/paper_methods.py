"""The paper's methods as tracking strategies (:mod:`breathvl.tracking.strategy`).

For frame t of a method that registers (:class:`RegistrationStrategy`):

1. perception: relative depth from the frame; lumens, tracked over frames; the
   anatomical landmark detector when one is configured.
2. initial pose ``s_t^0``: the semantic pose (the centerline point at the
   proposal's insertion depth along its branch, rotation of ``s_{t-1}``) when a
   proposal arrived since the last frame and passes the consistency check
   (δ_t = 1), else ``s_{t-1}``. A proposal that fails only the reachability check
   is still used when the previous one agreed with it (relocalization, see
   :meth:`PaperStrategy.relocalize`).
3. landmarks for ``L_lmk``: model landmarks kept where visibility × consistency
   with the proposal > 0.5; lumens mapped to the branches that lie ahead of
   ``s_t^0`` (the children and grandchildren of its branch, projected at ``s_t^0``,
   matched one-to-one).
4. registration: the FAM cost minimized from ``s_t^0``; on semantic frames and the
   first frame, the start's roll is first re-chosen by the cost
   (:func:`breathvl.registration.stage.reorient_start`).
5. the motion history is updated with the branch of ``s_t`` (the tracker's own
   estimate, never ground truth).

A frame whose depth estimate has no structure (wall contact, a white-out, a black
frame) is not registered: the pose is held and the frame's status says so
(``held:no-structure``); so is a frame whose remote perception or registration
did not answer (``held:perception-unavailable``, ``held:registration-unavailable``).

``semantic-only`` (:class:`SemanticOnlyStrategy`) registers nothing: the estimate
is the semantic pose of the latest valid proposal.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np

from breathvl.airway.map import VisibleLandmark
from breathvl.errors import InvalidCheckpoint, StageUnavailable
from breathvl.geometry import Pose
from breathvl.perception.base import LandmarkDetection
from breathvl.perception.lumen_naming import assign_branches
from breathvl.registration.cost import CostWeights
from breathvl.registration.options import RegistrationOptions
from breathvl.semantic.consistency import (
    REASON_UNREACHABLE,
    check_consistency,
    keep_landmarks,
    landmark_consistency_mask,
    semantic_initial_pose,
)
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.status import NO_STRUCTURE, OK, SEMANTIC_ONLY, FrameStatus
from breathvl.tracking.strategy import (
    FrameInput,
    FrameUpdate,
    Method,
    TrackerSettings,
    TrackingContext,
    with_registration,
)


class PaperStrategy:
    """What the paper's methods share: the start of a frame from a proposal that
    passes the consistency check, and the relocalization streak (the method's
    checkpoint state)."""

    offers_first: ClassVar[bool] = False

    def __init__(self, method: Method, context: TrackingContext) -> None:
        self.method = method
        self.context = context
        self.unreachable: list[str] = []

    @staticmethod
    def registration(method: Method, settings: TrackerSettings
                     ) -> tuple[CostWeights, RegistrationOptions]:
        """The method's weights and ``settings.registration``."""
        assert method.weights is not None, f"method {method.name} registers without weights"
        return method.weights, settings.registration

    @staticmethod
    def with_options(method: Method, settings: TrackerSettings, optimizer: str | None,
                     max_evaluations: int | None, render_width: int | None
                     ) -> TrackerSettings:
        """The registration's optimizer, budget and grid width as given."""
        return with_registration(settings, optimizer, max_evaluations, render_width)

    def state(self) -> dict[str, Any]:
        return {"unreachable": list(self.unreachable)}

    def restore(self, state: Any) -> None:
        try:
            unreachable = [str(b) for b in state["unreachable"]]
        except (KeyError, TypeError) as e:
            raise InvalidCheckpoint(f"malformed {self.method.name} state: {e!r}") from None
        self.unreachable = unreachable

    def relocalize(self, proposal: SemanticProposal, reason: str) -> bool:
        """Accept an unreachable proposal once ``relocalize_after`` consecutive
        confident proposals agree on it (within one tree edge of each other): the
        motion context itself comes from the tracker's estimates, and a lost tracker
        must not lock out the proposals that would bring it back."""
        tree = self.context.tree
        n = self.context.settings.relocalize_after
        streak = self.unreachable
        if n <= 0 or reason != REASON_UNREACHABLE or proposal.branch is None:
            streak.clear()
            return False
        streak.append(proposal.branch)
        del streak[:-n]
        if len(streak) < n:
            return False
        agree = all(len(tree.path_between(a, proposal.branch)) <= 2 for a in streak)
        if agree:
            streak.clear()
        return agree

    def start(self, proposal: SemanticProposal | None) -> tuple[Pose, bool]:
        """The frame's initial pose and δ_t: the semantic pose when ``proposal``
        passes the consistency check (or relocalizes), else the last pose."""
        ctx = self.context
        state, s = ctx.state, ctx.settings
        if proposal is None:
            return state.pose, False
        verdict = check_consistency(proposal, state.history.context(), ctx.tree,
                                    min_confidence=s.min_confidence, max_hops=s.max_hops)
        if verdict.valid or self.relocalize(proposal, verdict.reason):
            return semantic_initial_pose(ctx.tree, proposal, state.pose), True
        return state.pose, False

    def _finish(self, update: FrameUpdate) -> FrameUpdate:
        """The shared state after the frame: its pose, and its branch in the motion
        history."""
        state = self.context.state
        state.pose = update.pose
        if update.branch is not None:
            state.history.update(update.branch)
        return update


class SemanticOnlyStrategy(PaperStrategy):
    """``semantic-only``: no registration; the estimate is the semantic pose of the
    latest valid proposal, the branch and depth the latest proposal's. The frame is
    offered before the proposals are polled (no lag when the schedule's delay is
    0)."""

    offers_first: ClassVar[bool] = True

    def track(self, frame: FrameInput, proposal: SemanticProposal | None) -> FrameUpdate:
        ctx = self.context
        start, semantic_valid = self.start(proposal)
        last = ctx.state.last_proposal
        if last is not None and last.branch is not None and last.branch in ctx.tree:
            branch, depth = last.branch, float(np.clip(last.insertion_depth, 0.0, 1.0))
        else:
            branch, depth = ctx.where(start)
        timing = frame.timing
        timing["frame"] = (time.perf_counter() - frame.started) * 1000.0
        return self._finish(FrameUpdate(frame.index, frame.timestamp, start, branch, depth,
                                        semantic_valid, None, timing, SEMANTIC_ONLY, (),
                                        proposal))


class RegistrationStrategy(PaperStrategy):
    """The paper's methods that register: ``depth-reg`` and ``fam`` (never a
    proposal), ``breath-vl`` and ``breath-vl-depth`` (the consistency-checked
    semantic start); see the module docstring."""

    def _lumen_candidates(self, pose: Pose) -> list[VisibleLandmark]:
        ctx = self.context
        branch, _ = ctx.where(pose)
        ahead = set()
        frontier = [branch]
        for _ in range(ctx.settings.lumen_generations):
            frontier = [c for b in frontier for c in ctx.tree.children(b)]
            ahead.update(frontier)
        if not ahead:
            return []
        exclude = {b.name for b in ctx.tree} - ahead
        return ctx.amap.visible_branches(pose, ctx.intrinsics, exclude=exclude)

    def track(self, frame: FrameInput, proposal: SemanticProposal | None) -> FrameUpdate:
        start, semantic_valid = self.start(proposal)
        return self._finish(self._register(frame, start, semantic_valid, proposal))

    def _register(self, frame: FrameInput, start: Pose, semantic_valid: bool,
                  proposal: SemanticProposal | None) -> FrameUpdate:
        ctx = self.context
        assert ctx.registrar is not None
        s = ctx.settings
        timing = frame.timing
        t0 = time.perf_counter()
        try:
            percept = ctx.perception.perceive(frame.image)
        except StageUnavailable as e:
            return self._held(frame, start, semantic_valid, proposal,
                              FrameStatus.stage_unavailable(e.stage), ())
        k = ctx.intrinsics  # lumens and landmarks are in the camera's pixels
        lumens = ctx.lumens.track(percept.lumens, (k.height, k.width))
        detections: list[LandmarkDetection] = []
        if percept.landmarks:
            scale = min(k.height, k.width) / 200.0
            mask = landmark_consistency_mask(list(percept.landmarks), ctx.state.last_proposal,
                                             max_distance_px=s.landmark_match_px * scale)
            detections.extend(keep_landmarks(list(percept.landmarks), mask,
                                             threshold=s.landmark_threshold))
        named = {d.name for d in detections}
        candidates = [c for c in self._lumen_candidates(start) if c.name not in named]
        if candidates and lumens:
            detections.extend(assign_branches(lumens, candidates, (k.width, k.height)))
        timing["perception"] = (time.perf_counter() - t0) * 1000.0

        if not ctx.has_structure(percept.depth):
            timing["registration"] = 0.0
            return self._held(frame, start, semantic_valid, proposal, NO_STRUCTURE,
                              tuple(detections))

        t1 = time.perf_counter()
        reorient = (semantic_valid or frame.index == 0) and s.registration.reorients
        try:
            result = ctx.registrar.register(percept.depth, percept.response, detections, start,
                                            reorient)
        except StageUnavailable as e:
            timing["registration"] = (time.perf_counter() - t1) * 1000.0
            return self._held(frame, start, semantic_valid, proposal,
                              FrameStatus.stage_unavailable(e.stage), tuple(detections))
        timing["registration"] = (time.perf_counter() - t1) * 1000.0
        branch, p = ctx.where(result.pose)
        timing["frame"] = (time.perf_counter() - frame.started) * 1000.0
        return FrameUpdate(frame.index, frame.timestamp, result.pose, branch, p, semantic_valid,
                           result.cost, timing, OK, result.landmarks, proposal)

    def _held(self, frame: FrameInput, start: Pose, semantic_valid: bool,
              proposal: SemanticProposal | None, status: FrameStatus,
              landmarks: tuple[LandmarkDetection, ...]) -> FrameUpdate:
        """The update of a frame that was not registered: the pose stays ``start``."""
        branch, p = self.context.where(start)
        frame.timing["frame"] = (time.perf_counter() - frame.started) * 1000.0
        return FrameUpdate(frame.index, frame.timestamp, start, branch, p, semantic_valid, None,
                           frame.timing, status, landmarks, proposal)
