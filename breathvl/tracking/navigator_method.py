"""The ``navigator`` method as a tracking strategy (:mod:`breathvl.tracking.strategy`):
each frame is one step of the session's :class:`~breathvl.tracking.navigator.Navigator`.

The proposal re-weights the place belief, the hypotheses are costed and refined,
the motion context comes from the belief. A frame whose depth estimate has no
structure, or whose remote stage did not answer, is held: the belief diffuses (and
hears the proposal), the pose stays.

The navigator registers with its own weights when its settings give them (the cost
ablation) and its own depth grid width, refines its hypotheses with its own
compass search (so the paper's ``optimizer`` option is refused) and takes the
evaluation budget and grid width per refined hypothesis.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.tree import CenterlineTree
from breathvl.errors import InvalidCheckpoint, StageUnavailable
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.frame_motion import FrameMotion, FrameMotionEstimator
from breathvl.perception.lumens import Lumen
from breathvl.perception.working import WorkingCamera
from breathvl.registration.cost import CostWeights
from breathvl.registration.options import RegistrationOptions
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.navigator import Navigator
from breathvl.tracking.quality import TrackingQuality
from breathvl.tracking.status import NO_STRUCTURE, OK, FrameStatus
from breathvl.tracking.strategy import (
    FrameInput,
    FrameUpdate,
    Method,
    TrackerSettings,
    TrackingContext,
    UnsupportedOption,
    with_registration,
)


class SessionFrameMotion:
    """The frame motion of one session (:class:`FrameMotionEstimator`), its frames
    at the working resolution, with the depth that scales its advance taken from
    the map: the wall of a tube of the lumen's radius at the last pose, seen from
    its axis (``z = r / tan θ`` for a ray θ off the optical axis, at most
    ``MAX_TUBE_DEPTH_RADII`` radii)."""

    MAX_TUBE_DEPTH_RADII = 8.0

    def __init__(self, intrinsics: Intrinsics, tree: CenterlineTree,
                 depth_gain: float = 1.0) -> None:
        self.depth_gain = depth_gain
        self.camera = WorkingCamera.of(intrinsics)
        k = self.camera.working
        self.tree = tree
        self.estimator = FrameMotionEstimator(k)
        rays = k.pixel_rays().reshape(k.height, k.width, 3)
        off_axis = np.hypot(rays[..., 0], rays[..., 1]) / np.maximum(rays[..., 2], 1e-9)
        # z / r of the wall point each pixel sees: cot θ = 1 / tan θ
        self._unit_depth = np.minimum(1.0 / np.maximum(off_axis, 1e-9),
                                      self.MAX_TUBE_DEPTH_RADII)

    def update(self, image: NDArray[np.uint8], pose: Pose) -> FrameMotion | None:
        """The motion from the previous frame to ``image`` (camera-size RGB), the
        advance scaled for the lumen at ``pose`` (the previous estimate)."""
        small = self.camera.reduce(image)
        radius = float(self.tree.closest(pose.position[None, :]).radius[0])
        return self.estimator.update(small, self._unit_depth * (radius * self.depth_gain))

    def reset(self) -> None:
        """Forget the previous frame (the next one gives no motion)."""
        self.estimator.reset()


class NavigatorStrategy:
    """One session's ``navigator`` (see the module docstring)."""

    offers_first: ClassVar[bool] = False

    def __init__(self, method: Method, context: TrackingContext) -> None:
        if context.registrar is None:
            raise ValueError(f"method {method.name} needs a registrar")
        self.method = method
        self.context = context
        self.navigator = Navigator(context.amap, context.intrinsics, context.state.pose,
                                   context.settings.navigator,
                                   known_start=context.start is not None)
        nav = context.settings.navigator
        self.frame_motion = (SessionFrameMotion(context.intrinsics, context.amap.tree,
                                                nav.motion_depth_gain)
                             if nav.frame_motion else None)

    @staticmethod
    def registration(method: Method, settings: TrackerSettings
                     ) -> tuple[CostWeights, RegistrationOptions]:
        """The navigator's weights when set (``settings.navigator.weights``, the cost
        ablation), else the method's; ``settings.registration`` at the navigator's
        depth grid width and sampling (``settings.navigator.render_width``,
        ``depth_sampling``)."""
        assert method.weights is not None, f"method {method.name} registers without weights"
        nav = settings.navigator
        return (nav.weights if nav.weights is not None else method.weights,
                replace(settings.registration, render_width=nav.render_width,
                        depth_sampling=nav.depth_sampling))

    @staticmethod
    def with_options(method: Method, settings: TrackerSettings, optimizer: str | None,
                     max_evaluations: int | None, render_width: int | None
                     ) -> TrackerSettings:
        """The budget and grid width per refined hypothesis as given (the
        registration's too: its optimizer's reach bounds the centerline term); an
        optimizer is refused (the navigator has one search of its own)."""
        if optimizer is not None:
            raise UnsupportedOption(
                "optimizer", f"is an option of the paper's methods; {method.name} refines "
                             "its hypotheses with its own lockstep compass search")
        changes: dict[str, Any] = {}
        if max_evaluations is not None:
            changes["max_evaluations"] = max_evaluations
        if render_width is not None:
            changes["render_width"] = render_width
        settings = with_registration(settings, None, max_evaluations, render_width)
        return replace(settings, navigator=replace(settings.navigator, **changes))

    def state(self) -> dict[str, Any]:
        out = self.navigator.state()
        if self.frame_motion is not None:
            out["frame_motion"] = self.frame_motion.estimator.state()
        return out

    def restore(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise InvalidCheckpoint("the checkpoint's navigator state is not an object")
        self.navigator.restore(state)
        if self.frame_motion is not None:
            motion = state.get("frame_motion")
            if motion is None:  # a checkpoint from before it: the next frame has none
                self.frame_motion.reset()
                return
            try:
                self.frame_motion.estimator.restore(motion)
            except ValueError as e:
                raise InvalidCheckpoint(f"the checkpoint's frame motion: {e}") from None

    def track(self, frame: FrameInput, proposal: SemanticProposal | None) -> FrameUpdate:
        ctx = self.context
        nav = self.navigator
        assert ctx.registrar is not None
        state = ctx.state
        timing = frame.timing
        t0 = time.perf_counter()
        used = proposal if proposal is not None and proposal.branch is not None else None
        nav.begin_frame(frame.index)
        status = OK
        try:
            percept = ctx.perception.perceive(frame.image)
        except StageUnavailable as e:
            percept = None
            status = FrameStatus.stage_unavailable(e.stage)
        lumens: list[Lumen] = []
        if percept is not None:
            k = ctx.intrinsics  # lumens are in the camera's pixels
            lumens = ctx.lumens.track(percept.lumens, (k.height, k.width))
        motion = (self.frame_motion.update(frame.image, state.pose)
                  if self.frame_motion is not None else None)
        timing["perception"] = (time.perf_counter() - t0) * 1000.0
        t1 = time.perf_counter()
        cost: float | None = None
        quality: TrackingQuality
        if percept is not None and not ctx.has_structure(percept.depth):
            status = NO_STRUCTURE
        if status == OK:
            assert percept is not None
            try:
                step = nav.step(ctx.registrar, percept.depth, percept.response, (), used,
                                lumens, motion)
                pose, cost, quality = step.pose, step.cost, step.quality
            except StageUnavailable as e:
                status = FrameStatus.stage_unavailable(e.stage)
        if status != OK:
            if used is not None and nav.settings.use_belief:
                nav.belief.observe_proposal(used)
            quality = nav.hold(motion)
            pose = state.pose
        timing["registration"] = (time.perf_counter() - t1) * 1000.0
        state.pose = pose
        state.history.update(nav.branch())
        branch, p = ctx.where(pose)
        timing["frame"] = (time.perf_counter() - frame.started) * 1000.0
        return FrameUpdate(frame.index, frame.timestamp, pose, branch, p, used is not None, cost,
                           timing, status, (), proposal, quality)
