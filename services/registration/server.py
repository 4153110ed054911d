"""The registration service: a thin gRPC adapter over :class:`LocalRegistrar`
(``Register``: one frame from one initial pose; ``RegisterHypotheses``: one frame's
cost at many pose hypotheses, the best few refined).

Airway maps are loaded from Redis on first use (:class:`MapStore`) and kept, with
their renderers, in an LRU of ``map_cache_size`` maps; one registrar per (map
version, camera, weights, grid, optimizer), each used by one call at a time.
A restarted service reloads what it needs from Redis on the next call.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import grpc
import numpy as np
import redis

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.registration.cost import CostWeights
from breathvl.registration.options import (
    DEFAULT_REGISTRATION,
    OPTIMIZER_NAMES,
    RegistrationOptions,
)
from breathvl.registration.stage import LocalRegistrar
from breathvl_wire.v1 import common_pb2, registration_pb2, registration_pb2_grpc
from services.common import wire
from services.common.grpc_errors import abort_for
from services.common.grpc_server import INTERNAL_CONNECTION_AGE_S, Server, start_server
from services.common.lru import BuildCache
from services.common.maps import MapStore, RecentVersions
from services.common.metrics import FRAMES, MAPS_CACHED, STAGE_LATENCY
from services.common.patients import check_patient_id, patient_tag
from services.registration.settings import RegistrationSettings

SERVICE = "registration"
OPTIMIZERS = OPTIMIZER_NAMES
MAX_HYPOTHESES = 4096
"""Most poses one RegisterHypotheses call may cost."""
MAX_EVALUATIONS = 1000
"""Largest ``max_evaluations`` per refined hypothesis (the Track session's bound)."""
log = logging.getLogger("breathvl.registration")


@dataclass
class _Slot:
    registrar: LocalRegistrar
    lock: threading.Lock


def registration_options(request: registration_pb2.RegisterRequest,
                         settings: RegistrationSettings) -> RegistrationOptions:
    """The request's registration options; 0 or empty = the default (the grid's
    width: the service's ``render_width`` setting). ValueError for an unknown
    optimizer or depth sampling."""
    optimizer = request.optimizer or DEFAULT_REGISTRATION.optimizer
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r}; known: {', '.join(OPTIMIZERS)}")
    return RegistrationOptions(
        optimizer=optimizer,
        max_evaluations=request.max_evaluations or DEFAULT_REGISTRATION.max_evaluations,
        render_width=request.render_width or settings.render_width,
        reorient_rolls=request.reorient_rolls or DEFAULT_REGISTRATION.reorient_rolls,
        depth_sampling=request.depth_sampling or DEFAULT_REGISTRATION.depth_sampling)


def hypotheses_options(request: registration_pb2.RegisterHypothesesRequest,
                       settings: RegistrationSettings) -> RegistrationOptions:
    """The registrar options of a RegisterHypotheses request: the grid's width (0 =
    the service's ``render_width``) and the depth map's sampling (empty = ``area``),
    the rest at their defaults (the refinement is the lockstep compass search
    whatever the optimizer). ValueError for an unknown sampling."""
    return RegistrationOptions(
        render_width=request.render_width or settings.render_width,
        depth_sampling=request.depth_sampling or DEFAULT_REGISTRATION.depth_sampling)


def check_hypotheses(request: registration_pb2.RegisterHypothesesRequest) -> None:
    """ValueError naming the field for a request the registrar must not run: no pose,
    more than MAX_HYPOTHESES, a prior_cost of another length than the poses or with
    NaN (an infinite prior cost is allowed: that pose is refined last, if at all),
    max_evaluations above MAX_EVALUATIONS."""
    n = len(request.poses)
    if not 1 <= n <= MAX_HYPOTHESES:
        raise ValueError(f"poses: between 1 and {MAX_HYPOTHESES} hypotheses, got {n}")
    if request.prior_cost and len(request.prior_cost) != n:
        raise ValueError(f"prior_cost has {len(request.prior_cost)} values for {n} poses "
                         "(one per pose, or none)")
    if any(math.isnan(v) for v in request.prior_cost):
        raise ValueError("prior_cost must be numbers, got NaN")
    if request.max_evaluations > MAX_EVALUATIONS:
        raise ValueError(f"max_evaluations must be at most {MAX_EVALUATIONS}, "
                         f"got {request.max_evaluations}")


class RegistrationServicer(registration_pb2_grpc.RegistrationServicer):
    def __init__(self, settings: RegistrationSettings, store: MapStore) -> None:
        self.settings = settings
        self.store = store
        self.versions = RecentVersions(store)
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

    def _slot(self, patient_id: str, version: int, k: Intrinsics, weights: CostWeights,
              options: RegistrationOptions) -> _Slot:
        s = self.settings

        def build() -> _Slot:
            amap = self._map(patient_id, version)
            return _Slot(LocalRegistrar(amap, k, weights, options, threads=s.render_threads),
                         threading.Lock())

        return self.registrars.get((patient_id, version, k, weights, options), build)

    def Register(self, request: registration_pb2.RegisterRequest,  # noqa: N802
                 context: grpc.ServicerContext) -> registration_pb2.RegisterResponse:
        t0 = time.perf_counter()
        try:
            patient_id = check_patient_id(request.map.patient_id)
            version = self.versions.resolve(patient_id, request.map.version)
            k = wire.intrinsics_from_proto(request.camera)
            depth = wire.depth_from_proto(request.depth)
            weights = wire.weights_from_proto(request.weights)
            options = registration_options(request, self.settings)
            slot = self._slot(patient_id, version, k, weights, options)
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

    def RegisterHypotheses(self, request: registration_pb2.RegisterHypothesesRequest,  # noqa: N802
                           context: grpc.ServicerContext
                           ) -> registration_pb2.RegisterHypothesesResponse:
        t0 = time.perf_counter()
        try:
            patient_id = check_patient_id(request.map.patient_id)
            version = self.versions.resolve(patient_id, request.map.version)
            k = wire.intrinsics_from_proto(request.camera)
            depth = wire.depth_from_proto(request.depth)
            weights = wire.weights_from_proto(request.weights)
            check_hypotheses(request)
            poses = wire.poses_from_proto(request.poses)
            prior = np.asarray(request.prior_cost, dtype=np.float64) if request.prior_cost \
                else None
            refine_prior = (wire.refine_prior_from_proto(request.refine_prior)
                            if request.HasField("refine_prior") else None)
            slot = self._slot(patient_id, version, k, weights,
                              hypotheses_options(request, self.settings))
            with slot.lock:
                result = slot.registrar.register_hypotheses(
                    depth, wire.response_from_proto(request.depth_response),
                    [wire.landmark_from_proto(m) for m in request.landmarks], poses, prior,
                    int(request.refine),
                    request.max_evaluations or DEFAULT_REGISTRATION.max_evaluations,
                    refine_prior=refine_prior)
        except Exception as e:
            abort_for(context, e, SERVICE, "registration", log)
        elapsed = time.perf_counter() - t0
        STAGE_LATENCY.labels(SERVICE, "register_hypotheses").observe(elapsed)
        FRAMES.labels(SERVICE, "registered").inc()
        landmarks = result.refined[0].landmarks if result.refined else ()
        return registration_pb2.RegisterHypothesesResponse(
            costs=[float(c) for c in result.costs], refined_index=list(result.refined_index),
            refined=[registration_pb2.RegisteredPose(
                pose=pose, cost=r.cost, initial_cost=r.initial_cost,
                evaluations=r.evaluations) for r, pose in zip(
                    result.refined, wire.poses_to_proto([r.pose for r in result.refined]),
                    strict=True)],
            latency_ms=elapsed * 1000.0, map_version=version,
            landmarks=[wire.landmark_to_proto(d) for d in landmarks])


def serve(settings: RegistrationSettings) -> Server:
    store = MapStore(redis.Redis.from_url(settings.redis_url, socket_timeout=5.0))
    servicer = RegistrationServicer(settings, store)
    return start_server(
        settings.bind, settings.registration_port,
        lambda s: registration_pb2_grpc.add_RegistrationServicer_to_server(servicer, s),
        [registration_pb2.DESCRIPTOR.services_by_name["Registration"].full_name],
        max_workers=settings.workers, tls_cert=settings.tls_cert, tls_key=settings.tls_key,
        max_connection_age_s=INTERNAL_CONNECTION_AGE_S)
