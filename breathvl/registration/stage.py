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
from breathvl.registration.cost import CostWeights
from breathvl.registration.fam import FamCost, FrameObservation
from breathvl.registration.optimizer import Optimizer, optimizer_for
from breathvl.registration.options import DEFAULT_REGISTRATION, RegistrationOptions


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


class Registrar(Protocol):
    @property
    def reach(self) -> float:
        """How far (mm) registration may move the camera from its initial pose."""
        ...

    def register(self, depth: NDArray[np.floating], response: DepthResponse,
                 landmarks: Sequence[LandmarkDetection], start: Pose,
                 reorient: bool) -> Registered:
        """Register one frame's (H, W) relative depth (``response`` says what it
        measures) and landmarks (frame pixels) from ``start``. With ``reorient`` the
        start's roll is first re-chosen by the cost (:func:`reorient_start`)."""
        ...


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
    """

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, weights: CostWeights,
                 options: RegistrationOptions = DEFAULT_REGISTRATION, threads: int = 1) -> None:
        self.amap = amap
        self.intrinsics = intrinsics
        self.weights = weights
        self.options = options
        self.render_width = int(options.render_width)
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
            cost = FamCost(self.amap, self.intrinsics, self.weights, renderer=renderer)
            self._costs[response] = cost
        return cost

    def register(self, depth: NDArray[np.floating], response: DepthResponse,
                 landmarks: Sequence[LandmarkDetection], start: Pose,
                 reorient: bool) -> Registered:
        k = self.intrinsics
        if depth.shape != (k.height, k.width):
            raise ValueError(f"depth map is {depth.shape[1]}x{depth.shape[0]}, "
                             f"the camera is {k.width}x{k.height}")
        cost = self.cost(response)
        observation = cost.observe(depth, landmarks, near=start, reach=self.reach)
        evaluations = 0
        if reorient:
            start, evaluations = reorient_start(cost, observation, start, self.reorient_rolls)
        result = self.optimizer.optimize(cost, observation, start)
        return Registered(pose=result.pose, cost=result.cost, initial_cost=result.initial_cost,
                          evaluations=evaluations + result.evaluations,
                          landmarks=observation.landmarks)

