"""The registration stage of the tracker: the FAM cost minimized from an initial pose.

:class:`Registrar` is the interface the tracker calls once per registered frame;
:class:`LocalRegistrar` implements it in process (the registration service wraps
the same class), the gateway's registration client over the network.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.working import working_factor
from breathvl.registration.cost import CostWeights
from breathvl.registration.fam import FamCost, FrameObservation, fov_cells
from breathvl.registration.optimizer import Optimizer, optimizer_for, refine_many
from breathvl.registration.options import DEFAULT_REGISTRATION, RegistrationOptions
from breathvl.registration.refine_prior import RefinePrior


@dataclass(frozen=True)
class Registered:
    """The registration of one frame.

    Attributes:
        pose: camera-to-CT pose at the optimum, mm.
        cost: weighted FAM cost there; ``initial_cost`` at the (reoriented) start.
        evaluations: poses whose cost was computed (reorientation included).
        landmarks: the landmarks the landmark term used (those with a map point).
    """

    pose: Pose
    cost: float
    initial_cost: float
    evaluations: int
    landmarks: tuple[LandmarkDetection, ...]


@dataclass(frozen=True)
class ScoredHypotheses:
    """One frame's cost at many pose hypotheses, and the best few refined.

    Attributes:
        costs: (N,) weighted FAM cost at each given pose, in order.
        refined_index: indices (into the given poses) of the refined ones, best
            ``costs + prior_cost`` first.
        refined: the registration from each of them, same order.
    """

    costs: NDArray[np.float64]
    refined_index: tuple[int, ...]
    refined: tuple[Registered, ...]


class Registrar(Protocol):
    @property
    def reach(self) -> float:
        """How far (mm) registration may move the camera from its initial pose."""
        ...

    def register(self, depth: NDArray[np.floating], response: DepthResponse,
                 landmarks: Sequence[LandmarkDetection], start: Pose,
                 reorient: bool) -> Registered:
        """Register one frame's relative depth (at the frame's size, its working
        size or the grid's: :func:`depth_grid`) (``response`` says what it
        measures) and landmarks (frame pixels) from ``start``. With ``reorient`` the
        start's roll is first re-chosen by the cost (:func:`reorient_start`)."""
        ...

    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        """Cost one frame at every pose of ``poses`` (one render call), then refine
        the ``refine`` poses of lowest ``cost + prior_cost`` (``prior_cost``: (N,)
        extra cost the caller puts on each pose, e.g. its branch belief; None = 0)
        with the lockstep compass search (:func:`refine_many`), ``max_evaluations``
        each, one render call per iteration for all of them, minimizing the cost
        plus ``refine_prior`` (None: the cost alone; the costs returned are the
        cost alone either way). The centerline term searches the whole tree (the
        hypotheses may lie anywhere)."""
        ...


def grid_shape(intrinsics: Intrinsics, width: int) -> tuple[int, int]:
    """(height, width) of the depth grid a registrar of ``width`` samples (the
    :class:`~breathvl.registration.depth_render.DepthRenderer`'s shape: the camera's
    aspect ratio kept)."""
    return max(2, round(width * intrinsics.height / intrinsics.width)), int(width)


def check_depth_shape(depth: NDArray[np.floating], k: Intrinsics, width: int) -> None:
    """ValueError unless ``depth`` is (H, W) at the frame's size, at its working size
    (:func:`breathvl.perception.working.working_factor`) or the registration grid of
    ``width`` (:func:`grid_shape`)."""
    f = working_factor(k.width, k.height)
    shapes = {(k.height, k.width), (k.height // f, k.width // f), grid_shape(k, width)}
    if depth.shape not in shapes:
        size = "x".join(str(v) for v in depth.shape[::-1])
        raise ValueError(f"depth map is {size}; expected the camera's {k.width}x{k.height}, "
                         f"its working size {k.width // f}x{k.height // f} or the "
                         f"{grid_shape(k, width)[1]}x{grid_shape(k, width)[0]} grid")


def optimizer_reach(optimizer: Optimizer) -> float:
    """How far (mm) ``optimizer`` may move the camera: the corner of its box."""
    space = getattr(optimizer, "space", None)
    bound = space.translation_bound if space is not None else 25.0
    return float(np.sqrt(3.0) * bound)


def reorient_start(cost: FamCost, observation: FrameObservation, start: Pose,
             rolls: int) -> tuple[Pose, int]:
    """The best-cost rotation at ``start``'s position among ``rolls`` rolls about the
    optical axis of two view directions: ``start``'s own and the centerline's distal
    tangent there; returns it and the number of poses evaluated. One render call.
    A semantic pose (or the first frame) fixes the position well but inherits its
    rotation from a previous estimate, whose roll in a round lumen is barely
    observable."""
    tree = cost.amap.tree
    tangent = tree.closest(start.position[None, :]).tangent[0]
    views = [start.rotation, Pose.look_at(start.position, tangent, -start.rotation[:, 1]).rotation]
    turns = [Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()
             for a in np.arange(rolls) * (2 * np.pi / rolls)]
    rot = np.stack([v @ r for v in views for r in turns])
    pos = np.repeat(start.position[None, :], len(rot), axis=0)
    best = int(np.argmin(cost.evaluate(rot, pos, observation).total))
    return Pose(rot[best], start.position), len(rot)


class LocalRegistrar:
    """Registration in this process, on one map and camera.

    Args:
        amap, intrinsics: the patient's map and the scope's camera.
        weights: FAM term weights.
        options: the optimizer and its budget, the depth grid's width and the rolls
            tried per view direction when ``reorient`` is asked
            (:attr:`RegistrationOptions.registrar_rolls`).
        threads: threads per render call.
        fov: (H, W) bool, the scope's field of view at the camera's size
            (:class:`~breathvl.registration.fam.FamCost`); None = the whole frame.
            ValueError when it leaves too few cells of the depth grid
            (:func:`~breathvl.registration.fam.fov_cells`).
    """

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, weights: CostWeights,
                 options: RegistrationOptions = DEFAULT_REGISTRATION, threads: int = 1,
                 fov: NDArray[np.bool_] | None = None) -> None:
        self.amap = amap
        self.fov = fov
        self.intrinsics = intrinsics
        self.weights = weights
        self.options = options
        self.render_width = int(options.render_width)
        if fov is not None:  # refused now, not at the first frame's cost
            fov_cells(fov, grid_shape(intrinsics, self.render_width))
        self.optimizer: Optimizer = optimizer_for(options)
        self.reorient_rolls = options.registrar_rolls
        self.threads = int(threads)
        self._costs: dict[DepthResponse, FamCost] = {}

    @property
    def reach(self) -> float:
        return optimizer_reach(self.optimizer)

    def cost(self, response: DepthResponse) -> FamCost:
        """The FAM cost for estimates with ``response`` (one renderer each, kept)."""
        cost = self._costs.get(response)
        if cost is None:
            from breathvl.registration.depth_render import DepthRenderer

            renderer = DepthRenderer(self.amap, self.intrinsics, width=self.render_width,
                                     threads=self.threads, response=response)
            cost = FamCost(self.amap, self.intrinsics, self.weights, renderer=renderer,
                           fov=self.fov, depth_sampling=self.options.depth_sampling)
            self._costs[response] = cost
        return cost

    def register(self, depth: NDArray[np.floating], response: DepthResponse,
                 landmarks: Sequence[LandmarkDetection], start: Pose,
                 reorient: bool) -> Registered:
        check_depth_shape(depth, self.intrinsics, self.render_width)
        cost = self.cost(response)
        observation = cost.observe(depth, landmarks, near=start, reach=self.reach)
        evaluations = 0
        if reorient:
            start, evaluations = reorient_start(cost, observation, start, self.reorient_rolls)
        result = self.optimizer.optimize(cost, observation, start)
        return Registered(pose=result.pose, cost=result.cost, initial_cost=result.initial_cost,
                          evaluations=evaluations + result.evaluations,
                          landmarks=observation.landmarks)


    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        check_depth_shape(depth, self.intrinsics, self.render_width)
        if not poses:
            raise ValueError("register_hypotheses needs at least one pose")
        n = len(poses)
        prior = np.zeros(n) if prior_cost is None else np.asarray(prior_cost, dtype=np.float64)
        if prior.shape != (n,):
            raise ValueError(f"prior_cost has shape {prior.shape}, expected ({n},)")
        cost = self.cost(response)
        observation = cost.observe(depth, landmarks)
        rot = np.stack([p.rotation for p in poses])
        pos = np.stack([p.position for p in poses])
        costs = np.asarray(cost.evaluate(rot, pos, observation).total, dtype=np.float64)
        order = np.argsort(costs + prior, kind="stable")[: max(0, int(refine))]
        space = getattr(self.optimizer, "space", None)
        results = refine_many(cost, observation, [poses[i] for i in order], max_evaluations,
                              space=space, initial_costs=costs[order], prior=refine_prior)
        refined = tuple(Registered(pose=r.pose, cost=r.cost, initial_cost=r.initial_cost,
                                   evaluations=r.evaluations, landmarks=observation.landmarks)
                        for r in results)
        return ScoredHypotheses(costs=costs, refined_index=tuple(int(i) for i in order),
                                refined=refined)
