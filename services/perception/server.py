"""The perception service: a thin gRPC adapter over :class:`LocalPerception`.

One estimator set per camera (the shading estimator divides out the camera's own
vignetting) and, for a real scope, per (camera, optics): built as
:func:`breathvl.tracking.tracker.local_tracker` builds it (the real-scope lumen
detector, the calibrated vignetting in the shading depth, landmarks outside the
field of view dropped), on first use, and kept in an LRU.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import grpc

from breathvl.geometry import Intrinsics
from breathvl.perception.base import LandmarkDetector
from breathvl.perception.depth import make_depth_estimator
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.shipped import resolve_landmark_model
from breathvl.perception.stage import FovPerception, LocalPerception, Perception
from breathvl_wire.v1 import perception_pb2, perception_pb2_grpc
from services.common import wire
from services.common.grpc_errors import abort_for
from services.common.grpc_server import INTERNAL_CONNECTION_AGE_S, Server, start_server
from services.common.lru import BuildCache
from services.common.metrics import FRAMES, STAGE_LATENCY
from services.perception.settings import PerceptionSettings

SERVICE = "perception"
log = logging.getLogger("breathvl.perception")


@dataclass(frozen=True)
class Stage:
    """A built perception stage and its depth backend's name."""

    perception: Perception
    name: str


class PerceptionServicer(perception_pb2_grpc.PerceptionServicer):
    def __init__(self, settings: PerceptionSettings) -> None:
        self.settings = settings
        self._by_camera: BuildCache[Stage] = BuildCache(16)
        self._landmarks: LandmarkDetector | None = None
        landmark_model = resolve_landmark_model(settings.landmark_model)
        if landmark_model is not None:
            from breathvl.perception.landmarks import OnnxLandmarkDetector

            self._landmarks = OnnxLandmarkDetector(landmark_model,
                                                   providers=settings.providers())
        # fail at start, not on the first frame, for a bad backend or model file
        self.perception_for(Intrinsics.default_bronchoscope())

    def perception_for(self, k: Intrinsics,
                       request: perception_pb2.PerceiveRequest | None = None) -> Stage:
        """The stage for camera ``k`` and, when ``request`` has them, its optics
        (ValueError naming the field for optics that are malformed or do not fit)."""
        s = self.settings
        if request is None or not request.HasField("optics"):
            return self._by_camera.get(k, lambda: self._stage(LocalPerception(
                make_depth_estimator(s.depth_backend, k, s.depth_model, s.providers()),
                self._landmarks)))
        full, scale = wire.optics_camera(k, request.optics_width, request.optics_height)
        size = (full.width, full.height)
        msg = request.optics

        def build() -> Stage:
            optics = wire.optics_from_proto(msg, *size)
            depth = make_depth_estimator(s.depth_backend, k, s.depth_model, s.providers(),
                                         vignetting=optics.vignetting, vignetting_size=size)
            inner = LocalPerception(depth, self._landmarks,
                                    LumenDetector.for_scope(optics, size))
            return Stage(FovPerception(inner, optics.fov_mask(*size), scale=scale),
                         inner.name)

        return self._by_camera.get((k, size, msg.SerializeToString(deterministic=True)),
                                   build)

    @staticmethod
    def _stage(p: LocalPerception) -> Stage:
        return Stage(p, p.name)

    def Perceive(self, request: perception_pb2.PerceiveRequest,  # noqa: N802
                 context: grpc.ServicerContext) -> perception_pb2.PerceiveResponse:
        t0 = time.perf_counter()
        try:
            k = wire.intrinsics_from_proto(request.camera)
            frame = wire.decode_image(request.image)
            if frame.shape[:2] != (k.height, k.width):
                raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]}, the camera is "
                                 f"{k.width}x{k.height}")
            stage = self.perception_for(k, request)
            percept = stage.perception.perceive(frame)
        except Exception as e:
            abort_for(context, e, SERVICE, "perception", log)
        elapsed = time.perf_counter() - t0
        STAGE_LATENCY.labels(SERVICE, "perceive").observe(elapsed)
        FRAMES.labels(SERVICE, "perceived").inc()
        return perception_pb2.PerceiveResponse(
            depth=wire.depth_to_proto(percept.depth),
            depth_response=wire.response_to_proto(percept.response),
            depth_backend=stage.name,
            lumens=[wire.lumen_to_proto(lm) for lm in percept.lumens],
            landmarks=[wire.landmark_to_proto(d) for d in percept.landmarks],
            latency_ms=elapsed * 1000.0)


def serve(settings: PerceptionSettings) -> Server:
    servicer = PerceptionServicer(settings)
    return start_server(
        settings.bind, settings.perception_port,
        lambda s: perception_pb2_grpc.add_PerceptionServicer_to_server(servicer, s),
        [perception_pb2.DESCRIPTOR.services_by_name["Perception"].full_name],
        max_workers=settings.workers, tls_cert=settings.tls_cert, tls_key=settings.tls_key,
        max_connection_age_s=INTERNAL_CONNECTION_AGE_S)
