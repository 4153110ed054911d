"""The tracker's stages over the network: clients of the perception, registration
and vlm services that implement the library's interfaces
(:class:`~breathvl.perception.stage.Perception`,
:class:`~breathvl.registration.stage.Registrar`,
:class:`~breathvl.semantic.backend.SemanticBackend`).

Failure policy:
- perception and registration wait up to ``timeout`` s for the service
  (``wait_for_ready``: a restarting service is waited for); after that the frame is
  held (:class:`~breathvl.errors.StageUnavailable`), the session goes on;
- a frame the service refuses (INVALID_ARGUMENT) is a :class:`BadFrame`;
- the semantic service is never waited for: a call that fails becomes a rejected
  proposal, a :class:`SemanticUnavailable` (its ``rejected`` starts with
  :data:`REASON_SEMANTIC_UNAVAILABLE`), and ``available`` turns False until a call
  succeeds again;
- while the vlm service is still building the session's backend (a map whose
  atlas it has no cache of), a live session's proposals are such rejections
  (:data:`REASON_WARMING_UP`, without calling the service); a replay session's
  wait for the backend, so that its poses stay the library's.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import grpc
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame, StageUnavailable
from breathvl.geometry import Pose
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.stage import Percept, Perception
from breathvl.perception.working import (
    landmarks_to_frame,
    lumens_to_frame,
)
from breathvl.registration.cost import CostWeights
from breathvl.registration.fam import depth_grid, fov_cells
from breathvl.registration.optimizer import optimizer_for
from breathvl.registration.options import DEFAULT_REGISTRATION, RegistrationOptions
from breathvl.registration.refine_prior import RefinePrior
from breathvl.registration.stage import (
    Registered,
    ScoredHypotheses,
    grid_shape,
    optimizer_reach,
)
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal
from breathvl.semantic.working import proposal_to_frame
from breathvl_wire.v1 import (
    common_pb2,
    perception_pb2,
    perception_pb2_grpc,
    registration_pb2,
    registration_pb2_grpc,
    semantic_pb2,
    semantic_pb2_grpc,
)
from services.common import wire
from services.gateway.camera import SessionCamera

REASON_SEMANTIC_UNAVAILABLE = "semantic service unavailable"
REASON_WARMING_UP = (f"{REASON_SEMANTIC_UNAVAILABLE}: warming up: the vlm service is building "
                     "the semantic atlas of this map for this camera; tracking goes on "
                     "without proposals until it is ready")
"""Why a live session has no proposal yet (its stream's status says it)."""


class SemanticUnavailable(SemanticProposal):
    """The rejection :class:`RemoteSemanticBackend` answers when the vlm service
    did not: not a proposal of the service (the gateway neither counts nor forwards
    it), told apart by its type."""


def _stage_error(stage: str, e: grpc.RpcError) -> Exception:
    code = e.code() if hasattr(e, "code") else None
    details = e.details() if hasattr(e, "details") else str(e)
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return BadFrame(details or f"{stage} refused the frame")
    name = code.name if code is not None else "UNKNOWN"
    return StageUnavailable(stage, f"{name}: {details}")


class RemotePerception:
    """Perception by the perception service, at the working resolution: the frame
    goes reduced, as raw RGB; lumens and landmarks come back in working pixels and
    are returned in frame pixels, the depth map at the working size. With a real
    scope's optics (of the camera's, the cropped, frames: the frames given here are
    cropped already) the service applies them (``PerceiveRequest.optics``, with the
    camera's size as ``optics_width`` x ``optics_height``)."""

    def __init__(self, channel: grpc.Channel, camera: SessionCamera, timeout: float) -> None:
        self.stub = perception_pb2_grpc.PerceptionStub(channel)
        self.camera = camera
        self.timeout = timeout
        self.backend = ""

    def perceive(self, frame: NDArray[np.uint8]) -> Percept:
        c = self.camera
        f = c.factor
        request = perception_pb2.PerceiveRequest(image=c.working_image(frame),
                                                 camera=c.working_message, **c.optics_fields)
        try:
            res = self.stub.Perceive(request, timeout=self.timeout, wait_for_ready=True)
        except grpc.RpcError as e:
            raise _stage_error("perception", e) from None
        self.backend = res.depth_backend
        lumens = tuple(wire.lumen_from_proto(m) for m in res.lumens)
        found = tuple(wire.landmark_from_proto(m) for m in res.landmarks)
        return Percept(depth=wire.depth_from_proto(res.depth),
                       response=wire.response_from_proto(res.depth_response),
                       lumens=lumens_to_frame(lumens, f), landmarks=landmarks_to_frame(found, f))


class PerceptionAhead:
    """A perception stage that starts a frame's perception as soon as the frame is
    received (:meth:`ahead`), so that it runs while the frames before it are being
    registered: the stream's stages overlap. :meth:`perceive` of a frame handed to
    :meth:`ahead` returns that call's result (or raises its StageUnavailable); any
    other frame is perceived at once. One call at a time, in the order received;
    at most ``limit`` frames ahead (older ones are forgotten). Perception of a frame
    depends on that frame alone, so the results are those of the serial stream."""

    def __init__(self, inner: Perception, limit: int) -> None:
        self.inner = inner
        self.limit = max(1, int(limit))
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception-ahead")
        self._lock = threading.Lock()
        self._ahead: OrderedDict[int, tuple[NDArray[np.uint8], Future[Percept]]] = OrderedDict()

    def ahead(self, frame: NDArray[np.uint8]) -> None:
        """Start perceiving ``frame`` (the very array later given to :meth:`perceive`)."""
        with self._lock:
            while len(self._ahead) >= self.limit:
                _, (_, old) = self._ahead.popitem(last=False)
                old.cancel()
            self._ahead[id(frame)] = (frame, self._worker.submit(self.inner.perceive, frame))

    def perceive(self, frame: NDArray[np.uint8]) -> Percept:
        with self._lock:
            entry = self._ahead.pop(id(frame), None)
        if entry is not None and entry[0] is frame and not entry[1].cancelled():
            return entry[1].result()
        return self.inner.perceive(frame)

    def close(self) -> None:
        with self._lock:
            for _, future in self._ahead.values():
                future.cancel()
            self._ahead.clear()
        self._worker.shutdown(wait=True, cancel_futures=True)


class RemoteRegistrar:
    """Registration by the registration service on one patient's map version, as
    ``options`` say (the rolls sent: :attr:`RegistrationOptions.registrar_rolls`).

    The depth map goes as the grid the registrar samples (:func:`depth_grid` at
    ``render_width``, as ``options.depth_sampling`` says: the same resampling the
    registrar does itself, so the same result), not at the frame's size. With a
    real scope's field of view (``camera.fov``) the grid's cells that do not lie wholly inside it
    (:func:`~breathvl.registration.fam.fov_cells`) go as NaN, which the service
    leaves out of the depth term: the comparison of
    :class:`~breathvl.registration.stage.LocalRegistrar` with ``fov``. ValueError
    when the field of view leaves fewer than 4 cells of the grid."""

    def __init__(self, channel: grpc.Channel, map_ref: common_pb2.MapRef,
                 camera: SessionCamera, weights: CostWeights, timeout: float,
                 options: RegistrationOptions = DEFAULT_REGISTRATION) -> None:
        self.stub = registration_pb2_grpc.RegistrationStub(channel)
        self.map_ref = map_ref
        self.camera = camera.message
        self.weights = wire.weights_to_proto(weights)
        self.timeout = timeout
        self.options = options
        self.render_width = options.render_width
        self.grid = grid_shape(camera.intrinsics, self.render_width)
        self.outside = None if camera.fov is None else ~fov_cells(camera.fov, self.grid)
        self.optimizer = options.optimizer
        self.max_evaluations = options.max_evaluations
        self.reorient_rolls = options.registrar_rolls
        # the box the service's optimizer searches, for the centerline term's reach
        self._reach = optimizer_reach(optimizer_for(options))

    @property
    def reach(self) -> float:
        return self._reach

    def _grid(self, depth: NDArray[np.floating]) -> common_pb2.DepthMap:
        """The depth map as the grid sent, NaN outside the field of view."""
        grid = depth_grid(depth, self.grid, self.options.depth_sampling)
        if self.outside is not None and self.outside.any():
            grid = np.where(self.outside, np.float32(np.nan), grid).astype(np.float32)
        return wire.depth_to_proto(grid)

    def _call(self, rpc: Any, request: Any) -> Any:
        """``rpc(request)``, waiting up to ``timeout`` s for the service. Any failure
        is StageUnavailable: a depth map or option the service refuses
        (INVALID_ARGUMENT) is ours, not the frame's."""
        try:
            return rpc(request, timeout=self.timeout, wait_for_ready=True)
        except grpc.RpcError as e:
            err = _stage_error("registration", e)
            if isinstance(err, BadFrame):
                raise StageUnavailable("registration", str(err)) from None
            raise err from None

    def register(self, depth: NDArray[np.floating], response: DepthResponse,
                 landmarks: Sequence[LandmarkDetection], start: Pose,
                 reorient: bool) -> Registered:
        request = registration_pb2.RegisterRequest(
            map=self.map_ref, camera=self.camera,
            depth=self._grid(depth),
            depth_response=wire.response_to_proto(response),
            landmarks=[wire.landmark_to_proto(d) for d in landmarks],
            initial=wire.pose_to_proto(start), reorient=reorient, weights=self.weights,
            render_width=self.render_width, optimizer=self.optimizer,
            max_evaluations=self.max_evaluations, reorient_rolls=self.reorient_rolls,
            depth_sampling=self.options.depth_sampling)
        res = self._call(self.stub.Register, request)
        return Registered(pose=wire.pose_from_proto(res.pose), cost=res.cost,
                          initial_cost=res.initial_cost, evaluations=res.evaluations,
                          landmarks=tuple(wire.landmark_from_proto(m) for m in res.landmarks))

    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        """The service's ``RegisterHypotheses`` (same results as
        :meth:`LocalRegistrar.register_hypotheses` on the same map and camera);
        StageUnavailable when it does not answer or refuses the call."""
        request = registration_pb2.RegisterHypothesesRequest(
            map=self.map_ref, camera=self.camera,
            depth=self._grid(depth),
            depth_response=wire.response_to_proto(response),
            landmarks=[wire.landmark_to_proto(d) for d in landmarks],
            poses=wire.poses_to_proto(poses),
            prior_cost=[] if prior_cost is None else [float(c) for c in prior_cost],
            refine=max(0, int(refine)), max_evaluations=max(0, int(max_evaluations)),
            weights=self.weights, render_width=self.render_width,
            depth_sampling=self.options.depth_sampling)
        if refine_prior is not None:
            request.refine_prior.CopyFrom(wire.refine_prior_to_proto(refine_prior))
        res = self._call(self.stub.RegisterHypotheses, request)
        used = tuple(wire.landmark_from_proto(m) for m in res.landmarks)
        refined = tuple(Registered(pose=wire.pose_from_proto(r.pose), cost=r.cost,
                                   initial_cost=r.initial_cost, evaluations=r.evaluations,
                                   landmarks=used) for r in res.refined)
        return ScoredHypotheses(costs=np.asarray(res.costs, dtype=np.float64),
                                refined_index=tuple(int(i) for i in res.refined_index),
                                refined=refined)


class RemoteSemanticBackend:
    """Semantic proposals from the vlm service; never raises for a dead service.
    Frames go at the working resolution with the working camera (the service's
    backend is built for that camera; at the bench's 200×200 both are the frame's);
    the proposed landmarks come back in frame pixels, as the library's
    :class:`~breathvl.semantic.working.WorkingBackend` gives them. A real scope's
    optics go with every request (``SessionCamera.optics_fields``)."""

    name = "vlm-service"

    def __init__(self, channel: grpc.Channel, map_ref: common_pb2.MapRef,
                 camera: SessionCamera, timeout: float, self_context: bool = False,
                 ready: grpc.Future | None = None, wait_ready: bool = False) -> None:
        self.stub = semantic_pb2_grpc.SemanticStub(channel)
        self.ready = ready
        self.wait_ready = wait_ready
        self.map_ref = map_ref
        self.session_camera = camera
        self.camera = camera.working_message
        self.timeout = timeout
        self.self_context = self_context
        self._lock = threading.Lock()
        self._available = True
        self._message = ""

    @property
    def available(self) -> tuple[bool, str]:
        """(whether the last call succeeded, why not)."""
        with self._lock:
            return self._available, self._message

    def _set(self, ok: bool, message: str) -> None:
        with self._lock:
            self._available, self._message = ok, message

    def _warming(self) -> bool:
        """Whether the session's backend is still being built (the vlm service's
        Prepare call, :meth:`Downstream.prepare`, not done): with ``wait_ready`` (the
        replay schedule) this waits for it instead; a Prepare that failed is done
        (the calls then fail, or succeed, on their own)."""
        ready = self.ready
        if ready is None or ready.done():
            return False
        if not self.wait_ready:
            return True
        try:
            ready.result()
        except grpc.RpcError:
            pass
        return False

    def _unavailable(self, message: str, frame_index: int) -> SemanticProposal:
        self._set(False, message)
        rejection = SemanticProposal.rejection(message, frame=frame_index, latency_ms=0.0,
                                               backend=self.name)
        return SemanticUnavailable(**vars(rejection))

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        if self._warming():
            return self._unavailable(REASON_WARMING_UP, frame_index)
        c = self.session_camera
        request = semantic_pb2.ProposeRequest(
            map=self.map_ref, camera=self.camera, image=c.working_image(frame),
            frame=frame_index, has_context=context is not None,
            context=wire.context_to_proto(context or MotionContext()),
            self_context=self.self_context, **c.optics_fields)
        try:
            res = self.stub.Propose(request, timeout=self.timeout)
        except grpc.RpcError as e:
            code = e.code().name if hasattr(e, "code") else "UNKNOWN"
            message = f"{REASON_SEMANTIC_UNAVAILABLE}: {code}: {e.details() if hasattr(e, 'details') else e}"
            return self._unavailable(message, frame_index)
        self._set(True, "")
        return proposal_to_frame(wire.proposal_from_proto(res), c.factor)
