"""The registration service: a thin gRPC adapter over :class:`LocalRegistrar`.

Airway maps are loaded from Redis on first use (:class:`MapStore`) and kept, with
their renderers, in an LRU of ``map_cache_size`` maps; one registrar per (map
version, camera, weights, grid, optimizer), each used by one call at a time.
A restarted service reloads what it needs from Redis on the next call.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import grpc
import redis

from breathvl import wire
from breathvl.airway.map import AirwayMap
from breathvl.registration.options import (
    DEFAULT_REGISTRATION,
    OPTIMIZER_NAMES,
    RegistrationOptions,
)
from breathvl.registration.stage import LocalRegistrar
from breathvl.v1 import common_pb2, registration_pb2, registration_pb2_grpc
from services.common.grpc_errors import abort_for
from services.common.grpc_server import Server, start_server
from services.common.lru import BuildCache
from services.common.maps import MapStore
from services.common.metrics import FRAMES, MAPS_CACHED, STAGE_LATENCY
from services.common.patients import check_patient_id, patient_tag
from services.registration.settings import RegistrationSettings

SERVICE = "registration"
OPTIMIZERS = OPTIMIZER_NAMES
log = logging.getLogger("breathvl.registration")


@dataclass
class _Slot:
    registrar: LocalRegistrar
    lock: threading.Lock


def registration_options(request: registration_pb2.RegisterRequest,
                         settings: RegistrationSettings) -> RegistrationOptions:
    """The request's registration options; 0 or empty = the default (the grid's
    width: the service's ``render_width`` setting). ValueError for an unknown
    optimizer."""
    optimizer = request.optimizer or DEFAULT_REGISTRATION.optimizer
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r}; known: {', '.join(OPTIMIZERS)}")
    return RegistrationOptions(
        optimizer=optimizer,
        max_evaluations=request.max_evaluations or DEFAULT_REGISTRATION.max_evaluations,
        render_width=request.render_width or settings.render_width,
        reorient_rolls=request.reorient_rolls or DEFAULT_REGISTRATION.reorient_rolls)


class RegistrationServicer(registration_pb2_grpc.RegistrationServicer):
    def __init__(self, settings: RegistrationSettings, store: MapStore) -> None:
        self.settings = settings
        self.store = store
        self.maps: BuildCache[AirwayMap] = BuildCache(settings.map_cache_size)
        self.registrars: BuildCache[_Slot] = BuildCache(4 * settings.map_cache_size)

    def _map(self, patient_id: str, version: int) -> AirwayMap:
        def load() -> AirwayMap:
            t0 = time.perf_counter()
            amap, _ = self.store.get(patient_id, version)
            log.info("map loaded", extra={"patient": patient_tag(patient_id), "version": version,
                                          "load_ms": round((time.perf_counter() - t0) * 1e3, 1)})
            return amap

        amap = self.maps.get((patient_id, version), load)
        MAPS_CACHED.labels(SERVICE).set(len(self.maps))
        return amap

    def Prepare(self, request: common_pb2.MapRef,  # noqa: N802
                context: grpc.ServicerContext) -> registration_pb2.PrepareMapResponse:
        t0 = time.perf_counter()
        try:
            patient_id = check_patient_id(request.patient_id)
            version = self.store.resolve(patient_id, request.version)
            before = len(self.maps)
            self._map(patient_id, version).raycaster  # noqa: B018 - builds the BVH
        except Exception as e:
            abort_for(context, e, SERVICE, "map preparation", log)
        loaded = len(self.maps) != before
        return registration_pb2.PrepareMapResponse(
            map_version=version, load_ms=(time.perf_counter() - t0) * 1000.0 if loaded else 0.0)

    def Register(self, request: registration_pb2.RegisterRequest,  # noqa: N802
                 context: grpc.ServicerContext) -> registration_pb2.RegisterResponse:
        t0 = time.perf_counter()
        s = self.settings
        try:
            patient_id = check_patient_id(request.map.patient_id)
            version = self.store.resolve(patient_id, request.map.version)
            k = wire.intrinsics_from_proto(request.camera)
            depth = wire.depth_from_proto(request.depth)
            weights = wire.weights_from_proto(request.weights)
            options = registration_options(request, s)
            key = (patient_id, version, k, weights, options)

            def build() -> _Slot:
                amap = self._map(patient_id, version)
                return _Slot(LocalRegistrar(amap, k, weights, options,
                                            threads=s.render_threads), threading.Lock())

            slot = self.registrars.get(key, build)
            with slot.lock:
                result = slot.registrar.register(
                    depth, wire.response_from_proto(request.depth_response),
                    [wire.landmark_from_proto(m) for m in request.landmarks],
                    wire.pose_from_proto(request.initial), request.reorient)
        except Exception as e:
            abort_for(context, e, SERVICE, "registration", log)
        elapsed = time.perf_counter() - t0
        STAGE_LATENCY.labels(SERVICE, "register").observe(elapsed)
        FRAMES.labels(SERVICE, "registered").inc()
        return registration_pb2.RegisterResponse(
            pose=wire.pose_to_proto(result.pose), cost=result.cost,
            initial_cost=result.initial_cost, evaluations=result.evaluations,
            latency_ms=elapsed * 1000.0, map_version=version,
            landmarks=[wire.landmark_to_proto(d) for d in result.landmarks])


def serve(settings: RegistrationSettings) -> Server:
    store = MapStore(redis.Redis.from_url(settings.redis_url, socket_timeout=5.0))
    servicer = RegistrationServicer(settings, store)
    return start_server(
        settings.bind, settings.registration_port,
        lambda s: registration_pb2_grpc.add_RegistrationServicer_to_server(servicer, s),
        [registration_pb2.DESCRIPTOR.services_by_name["Registration"].full_name],
        max_workers=settings.workers, tls_cert=settings.tls_cert, tls_key=settings.tls_key)
