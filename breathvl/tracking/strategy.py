"""What a tracking method does with one frame, as a strategy.

The :class:`~breathvl.tracking.tracker.Tracker` keeps what every method shares: the
session's state (:class:`SessionState`: pose, last proposal, motion history), its
checkpoints, the semantic loop's offer and poll, and the frame's timing. A
method's per-frame step is a :class:`TrackingStrategy`, one implementation per
kind of method:

- :class:`~breathvl.tracking.paper_methods.RegistrationStrategy`: the paper's
  methods that register (``depth-reg``, ``fam``, ``breath-vl``, ``breath-vl-depth``);
- :class:`~breathvl.tracking.paper_methods.SemanticOnlyStrategy`: ``semantic-only``;
- :class:`~breathvl.tracking.navigator_method.NavigatorStrategy`: ``navigator``.

A strategy is built from a :class:`TrackingContext` (the map, camera, settings,
stages and the shared state it reads and updates), and says how a method
registers (:meth:`TrackingStrategy.registration`) and which tracking options it
takes (:meth:`TrackingStrategy.with_options`), so that no caller tests which
method it has.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import CenterlineTree
from breathvl.errors import BreathVLError
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import LandmarkDetection
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.stage import Perception
from breathvl.registration.cost import CostWeights
from breathvl.registration.options import DEFAULT_REGISTRATION, RegistrationOptions
from breathvl.registration.stage import Registrar
from breathvl.semantic.context import MotionHistory
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.navigator_settings import NavigatorSettings
from breathvl.tracking.quality import TrackingQuality
from breathvl.tracking.schedule import PAPER_SEMANTIC_LATENCY_S
from breathvl.tracking.start import StartHint
from breathvl.tracking.status import FrameStatus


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
            is (0 = never; see
            :meth:`~breathvl.tracking.paper_methods.RegistrationStrategy.relocalize`).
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
class SessionState:
    """What every method keeps from frame to frame: the last pose (camera-to-CT,
    mm), the last proposal that arrived, and the motion history the semantic loop's
    context is made of."""

    pose: Pose
    last_proposal: SemanticProposal | None = None
    history: MotionHistory = field(default_factory=MotionHistory)


@dataclass(frozen=True)
class FrameInput:
    """One frame as a strategy tracks it: the (H, W, 3) uint8 RGB image (checked),
    its index and capture time (s), the ``perf_counter`` time its tracking started
    and the frame's timing (ms per stage), which the strategy fills in."""

    image: NDArray[np.uint8]
    index: int
    timestamp: float
    started: float
    timing: dict[str, float]


@dataclass
class TrackingContext:
    """The parts of one session a strategy works with.

    Attributes:
        amap, intrinsics: the patient's map and the scope's camera (frames' pixels).
        settings: the tracker's settings.
        perception, registrar: the stages (``registrar`` None for a method that
            does not register).
        lumens: the session's lumen detector and tracks.
        state: the shared state (the tracker replaces it on restore).
        start: the navigation UI's start hint, None when the start is the method's.
    """

    amap: AirwayMap
    intrinsics: Intrinsics
    settings: TrackerSettings
    perception: Perception
    registrar: Registrar | None
    lumens: LumenDetector
    state: SessionState
    start: StartHint | None = None

    @property
    def tree(self) -> CenterlineTree:
        return self.amap.tree

    def where(self, pose: Pose) -> tuple[str, float]:
        """The branch and insertion depth of ``pose``'s position."""
        names, depth = self.tree.locate(pose.position[None, :])
        return names[0], float(depth[0])

    def has_structure(self, depth: NDArray[np.float32]) -> bool:
        """Whether a depth estimate can be registered (its log-depth standard
        deviation reaches ``settings.min_structure``)."""
        return float(np.log(np.maximum(depth, 1e-6)).std()) >= self.settings.min_structure


def with_registration(settings: TrackerSettings, optimizer: str | None,
                      max_evaluations: int | None, render_width: int | None
                      ) -> TrackerSettings:
    """``settings`` with the registration's optimizer, budget and grid width where
    given (None = as they are)."""
    reg = settings.registration
    return replace(settings, registration=replace(
        reg, optimizer=optimizer or reg.optimizer,
        max_evaluations=max_evaluations or reg.max_evaluations,
        render_width=render_width or reg.render_width))


class UnsupportedOption(BreathVLError):
    """A tracking option given to a method that does not take it. ``option`` is the
    option's name (``optimizer``); the message starts with it, so that a caller can
    put its own spelling before it (``--optimizer``, ``options.optimizer``)."""

    def __init__(self, option: str, why: str) -> None:
        super().__init__(f"{option} {why}")
        self.option = option
        self.why = why


class TrackingStrategy(Protocol):
    """One tracking method's per-frame step on one session.

    ``offers_first``: the frame is offered to the semantic loop before the
    proposals due are polled (a method whose estimate is the frame's own proposal);
    otherwise after the step."""

    offers_first: ClassVar[bool]

    def track(self, frame: FrameInput, proposal: SemanticProposal | None) -> FrameUpdate:
        """Track ``frame``, given the proposal that reached it (if any; the tracker
        has already made it ``state.last_proposal``): update the context's
        ``state.pose`` and ``state.history`` and return the frame's update (its
        ``timing_ms`` is ``frame.timing``). Raises BadFrame, changing nothing, for
        a frame the stages refuse."""
        ...

    def state(self) -> dict[str, Any]:
        """The method's own part of a checkpoint, JSON-ready."""
        ...

    def restore(self, state: Any) -> None:
        """Take back :meth:`state`'s value. Raises InvalidCheckpoint, changing
        nothing, when it does not fit this method and map or is malformed."""
        ...


class StrategyFactory(Protocol):
    """A kind of :class:`TrackingStrategy`: how its methods register and which
    options they take, and the strategy of one session."""

    def __call__(self, method: Method, context: TrackingContext) -> TrackingStrategy: ...

    @staticmethod
    def registration(method: Method, settings: TrackerSettings
                     ) -> tuple[CostWeights, RegistrationOptions]:
        """The cost weights and registration options ``method`` registers with."""
        ...

    @staticmethod
    def with_options(method: Method, settings: TrackerSettings, optimizer: str | None,
                     max_evaluations: int | None, render_width: int | None
                     ) -> TrackerSettings:
        """``settings`` with the registration options a user gave (None = not
        given). Raises :class:`UnsupportedOption` for an option the method does
        not take."""
        ...


@dataclass(frozen=True)
class Method:
    """A tracking method: its name, how it registers, whether it asks the semantic
    loop, and its strategy (what it does on each frame).

    ``semantic_interval_s`` is how often the method asks the semantic loop (live:
    the schedule's minimum interval; replay: every ``ceil(interval · fps)`` frames)
    and ``semantic_latency_s`` the answer's lag in replay (``ceil(latency · fps)``
    frames). The paper's methods use the paper's 240 ms for both: a proposal
    re-initializes their registration, and more often made them worse. The
    ``navigator`` treats a proposal as evidence, so it asks as often as the
    embedded atlas answers (it takes 10–30 ms on 2 cores): every 120 ms, one frame
    of lag at 15 fps."""

    name: str
    weights: CostWeights | None  # None = no registration
    semantic: bool
    strategy: StrategyFactory
    semantic_interval_s: float = PAPER_SEMANTIC_LATENCY_S
    semantic_latency_s: float = PAPER_SEMANTIC_LATENCY_S

    @property
    def registers(self) -> bool:
        return self.weights is not None

    @property
    def self_context(self) -> bool:
        """The semantic loop's motion context is made of the backend's own answers
        (the method does not register them: ``semantic-only``)."""
        return not self.registers

    def registration(self, settings: TrackerSettings
                     ) -> tuple[CostWeights, RegistrationOptions]:
        """The cost weights and registration options this method registers with
        (the in-process tracker's registrar and the gateway's remote one)."""
        return self.strategy.registration(self, settings)

    def with_options(self, settings: TrackerSettings, optimizer: str | None = None,
                     max_evaluations: int | None = None, render_width: int | None = None
                     ) -> TrackerSettings:
        """``settings`` with the registration options a user gave (None = not
        given); :class:`UnsupportedOption` for one this method does not take."""
        return self.strategy.with_options(self, settings, optimizer, max_evaluations,
                                          render_width)

    def new_strategy(self, context: TrackingContext) -> TrackingStrategy:
        """This method's strategy for one session."""
        return self.strategy(self, context)
