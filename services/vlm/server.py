"""The vlm (semantic) service: a thin gRPC adapter over a semantic backend.

The backend is chosen by configuration (``BREATHVL_SEMANTIC_BACKEND``, default the
embedded ``atlas``); one backend per (map version, camera, context source, a real
scope's optics), built on first use from the map in Redis and kept in an LRU. The atlas's rendered views
(seconds per map and camera) come from the map's cache in Redis, rendered when the
map was stored (:mod:`services.common.map_caches`), or are rendered here on a miss
and stored there. With ``openai`` every patient's backend shares one
:class:`~breathvl.semantic.openai.client.OpenAIClient` (one connection pool, one
circuit breaker for the one model server), configured by the ``vlm_*`` fields of the
settings (``BREATHVL_VLM_*``), whose counters are exported as the ``breathvl_vlm_*``
metrics.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import grpc
import redis

from breathvl.airway.map import AirwayMap
from breathvl.errors import BreathVLError
from breathvl.geometry import Intrinsics
from breathvl.semantic.atlas import AtlasBackend, AtlasSettings
from breathvl.semantic.atlas_cache import (
    atlas_digest,
    atlas_from_descriptors,
    descriptors_from_bytes,
    descriptors_to_bytes,
)
from breathvl.semantic.backend import (
    VLM_BACKENDS,
    SemanticBackend,
    backend_names,
    make_backend,
)
from breathvl.semantic.openai.config import redact_url
from breathvl.tracking.methods import scope_backend_options, semantic_backend_options
from breathvl_wire.v1 import common_pb2, semantic_pb2, semantic_pb2_grpc
from services.common import wire
from services.common.grpc_errors import abort_for
from services.common.grpc_server import INTERNAL_CONNECTION_AGE_S, Server, start_server
from services.common.lru import BuildCache
from services.common.map_caches import MapCaches, camera_digest
from services.common.maps import MapStore, RecentVersions
from services.common.metrics import PROPOSALS, STAGE_LATENCY, VLM_STATS
from services.common.patients import check_patient_id, patient_tag
from services.vlm.settings import VlmSettings

if TYPE_CHECKING:
    from breathvl.semantic.openai.client import OpenAIClient

SERVICE = "vlm"
DESCRIBE_TIMEOUT_S = 0.8
"""How long Describe waits for the model server's model list (the gateway's
readiness check waits 1 s in all)."""
log = logging.getLogger("breathvl.vlm")


class UnknownBackendSetting(ValueError):
    pass


class SemanticServicer(semantic_pb2_grpc.SemanticServicer):
    def __init__(self, settings: VlmSettings, store: MapStore) -> None:
        if settings.semantic_backend not in backend_names():
            raise UnknownBackendSetting(
                f"BREATHVL_SEMANTIC_BACKEND={settings.semantic_backend!r} is not a semantic "
                f"backend; known: {', '.join(backend_names())}")
        self.settings = settings
        self.store = store
        self.caches = MapCaches(store.redis, store.prefix)
        self.versions = RecentVersions(store)
        self.backends: BuildCache[SemanticBackend] = BuildCache(settings.backend_cache_size)
        self._client: OpenAIClient | None = None
        self._client_lock = threading.Lock()

    def openai_client(self) -> OpenAIClient:
        """The one client of the ``openai`` backend, made on first use from the
        settings. Raises BackendUnavailable (no base URL or model, a bad prompt file)."""
        with self._client_lock:
            if self._client is None:
                from breathvl.semantic.openai.client import OpenAIClient

                config = self.settings.openai_config()
                self._client = OpenAIClient(config)
                VLM_STATS.add(SERVICE, self._client)
                log.info("openai backend client", extra={"model": config.model,
                                                         "prompt": self._client.prompt.version})
            return self._client

    def _backend(self, patient_id: str, version: int, k: Intrinsics, self_context: bool,
                 request: semantic_pb2.PrepareRequest | semantic_pb2.ProposeRequest | None
                 = None) -> SemanticBackend:
        """The backend for the map version, camera ``k``, context source and, when
        ``request`` has them, a real scope's optics (applied as ``breathvl track``
        applies them: :func:`~breathvl.tracking.methods.scope_backend_options`;
        ValueError naming the field for optics that are malformed or do not fit)."""
        name = self.settings.semantic_backend
        optics_key: tuple[object, ...] = ()
        full = k
        if request is not None and request.HasField("optics"):
            full, _ = wire.optics_camera(k, request.optics_width, request.optics_height)
            optics_key = (full, request.optics.SerializeToString(deterministic=True))

        def build() -> SemanticBackend:
            t0 = time.perf_counter()
            options = semantic_backend_options(name, self_context)
            if optics_key:
                assert request is not None
                optics = wire.optics_from_proto(request.optics, full.width, full.height)
                try:
                    options = scope_backend_options(name, options, optics, full, k)
                except BreathVLError as e:
                    raise ValueError(f"optics: {e}") from None
            amap, _ = self.store.get(patient_id, version)
            cached = False
            if name in VLM_BACKENDS:
                options["client"] = self.openai_client()
            if name == "atlas":
                backend, cached = self._atlas(patient_id, version, amap, k, options)
            elif name == "atlas+openai":
                client = options.pop("client")
                atlas, cached = self._atlas(patient_id, version, amap, k, options)
                backend = make_backend(name, amap, k, client=client, atlas=atlas)
            else:
                backend = make_backend(name, amap, k, **options)
            log.info("backend built", extra={"backend": name, "patient": patient_tag(patient_id),
                                             "version": version, "from_cache": cached,
                                             "build_ms": round((time.perf_counter() - t0) * 1e3)})
            return backend

        return self.backends.get((patient_id, version, k, self_context, *optics_key), build)

    def _atlas(self, patient_id: str, version: int, amap: AirwayMap, k: Intrinsics,
               options: dict[str, Any]) -> tuple[SemanticBackend, bool]:
        """The atlas backend from the map's cache in Redis (rendered when the map was
        stored, :mod:`services.common.map_caches`), or rendered here and stored there
        for the next replica; (backend, whether it came from the cache). The camera is
        remembered, so that the next map's cache job renders for it too."""
        caches = self.caches
        digest = atlas_digest(k, options)
        data = None
        try:
            # the map's cache job renders for the cameras known when it starts
            known = camera_digest(k) in {camera_digest(c) for c in caches.cameras()}
            caches.remember_camera(k)
            if digest:
                data = caches.atlas(patient_id, version, digest)
                if data is None and known:
                    data = caches.wait_atlas(patient_id, version, digest,
                                             self.settings.atlas_wait_s)
        except redis.RedisError as e:
            log.warning("map cache unreadable", extra={"error": str(e)})
        if data is not None:
            settings = options.get("settings") or AtlasSettings()
            try:
                desc = descriptors_from_bytes(data, settings.rings * settings.angles)
                return atlas_from_descriptors(amap, k, desc, **options), True
            except ValueError as e:
                log.warning("map cache entry ignored", extra={"error": str(e)})
        backend = make_backend("atlas", amap, k, **options)
        if digest is not None and isinstance(backend, AtlasBackend):
            try:
                caches.put_atlas(patient_id, version, digest, descriptors_to_bytes(backend))
            except redis.RedisError as e:
                log.warning("map cache not stored", extra={"error": str(e)})
        return backend, False

    def Prepare(self, request: semantic_pb2.PrepareRequest,  # noqa: N802
                context: grpc.ServicerContext) -> semantic_pb2.PrepareResponse:
        t0 = time.perf_counter()
        try:
            patient_id = check_patient_id(request.map.patient_id)
            version = self.store.resolve(patient_id, request.map.version)
            before = len(self.backends)
            self._backend(patient_id, version, wire.intrinsics_from_proto(request.camera),
                          request.self_context, request)
        except Exception as e:
            abort_for(context, e, SERVICE, "semantic", log)
        built = len(self.backends) != before
        return semantic_pb2.PrepareResponse(
            backend=self.settings.semantic_backend,
            build_ms=(time.perf_counter() - t0) * 1000.0 if built else 0.0)

    def Describe(self, request: semantic_pb2.DescribeRequest,  # noqa: N802
                 context: grpc.ServicerContext) -> semantic_pb2.DescribeResponse:
        """Which backend answers; for ``openai`` and ``atlas+openai`` the model, its
        server (without credentials), the prompt and whether the server lists the model
        now."""
        name = self.settings.semantic_backend
        if name not in VLM_BACKENDS:
            return semantic_pb2.DescribeResponse(backend=name)
        try:
            client = self.openai_client()
        except BreathVLError as e:  # unusable settings: said, not raised
            return semantic_pb2.DescribeResponse(backend=name, model_server=str(e)[:300])
        return semantic_pb2.DescribeResponse(
            backend=name, model=client.config.model,
            base_url=redact_url(client.config.base_url), prompt=client.prompt.version,
            model_server=client.check_server(DESCRIBE_TIMEOUT_S))

    def Propose(self, request: semantic_pb2.ProposeRequest,  # noqa: N802
                context: grpc.ServicerContext) -> common_pb2.SemanticProposal:
        t0 = time.perf_counter()
        try:
            patient_id = check_patient_id(request.map.patient_id)
            version = self.versions.resolve(patient_id, request.map.version)
            k = wire.intrinsics_from_proto(request.camera)
            backend = self._backend(patient_id, version, k, request.self_context, request)
            frame = wire.decode_image(request.image)
            if frame.shape[:2] != (k.height, k.width):
                raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]}, the camera is "
                                 f"{k.width}x{k.height}")
            motion = wire.context_from_proto(request.context) if request.has_context else None
            proposal = backend.propose(frame, int(request.frame), motion)
        except Exception as e:
            abort_for(context, e, SERVICE, "semantic", log)
        STAGE_LATENCY.labels(SERVICE, "propose").observe(time.perf_counter() - t0)
        PROPOSALS.labels(SERVICE, "rejected" if proposal.rejected else "made").inc()
        return wire.proposal_to_proto(proposal)


def serve(settings: VlmSettings) -> Server:
    store = MapStore(redis.Redis.from_url(settings.redis_url, socket_timeout=5.0))
    servicer = SemanticServicer(settings, store)
    if settings.semantic_backend in VLM_BACKENDS:
        servicer.openai_client()  # a missing BREATHVL_VLM_BASE_URL stops the start here
    return start_server(
        settings.bind, settings.vlm_port,
        lambda s: semantic_pb2_grpc.add_SemanticServicer_to_server(servicer, s),
        [semantic_pb2.DESCRIPTOR.services_by_name["Semantic"].full_name],
        max_workers=settings.workers, tls_cert=settings.tls_cert, tls_key=settings.tls_key,
        max_connection_age_s=INTERNAL_CONNECTION_AGE_S)
