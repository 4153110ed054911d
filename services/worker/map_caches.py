"""The map cache job (:mod:`services.common.map_caches`): render a stored map
version's atlas for every known camera and keep it in Redis, where every vlm
replica finds it. Enqueued by :meth:`MapStore.put`; run by the worker, which takes
its queue before the QA jobs'.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import redis
from rq import get_current_job

from breathvl.semantic.atlas_cache import atlas_digest, descriptors_to_bytes
from breathvl.tracking.methods import semantic_backend_options
from services.common.map_caches import MapCaches
from services.common.maps import MapStore
from services.common.patients import UnknownPatient, patient_tag

log = logging.getLogger("breathvl.worker")


def build_atlases(store: MapStore, caches: MapCaches, patient_id: str, version: int
                  ) -> dict[str, Any]:
    """Render and store the atlas of the version for each known camera that has
    none yet (the options the vlm service uses for the ``atlas`` backend: one
    render serves the methods with and without self-context). Returns what it
    did: ``{"atlases": built, "kept": already there, "build_ms": ...}``."""
    from breathvl.semantic.atlas import AtlasBackend

    t0 = time.perf_counter()
    amap, _ = store.get(patient_id, version)
    options = semantic_backend_options("atlas", False)
    built = kept = 0
    for k in caches.cameras():
        digest = atlas_digest(k, options)
        if digest is None:
            continue
        if caches.atlas(patient_id, version, digest) is not None:
            kept += 1
            continue
        caches.put_atlas(patient_id, version, digest,
                         descriptors_to_bytes(AtlasBackend(amap, k, **options)))
        built += 1
    return {"atlases": built, "kept": kept,
            "build_ms": round((time.perf_counter() - t0) * 1000.0, 1)}


def build_map_caches(patient_id: str, version: int, prefix: str = "breathvl") -> dict[str, Any]:
    """The RQ job: the version's caches, then its ``caches`` record (done). A map
    deleted meanwhile is nothing to do."""
    job = get_current_job()
    assert job is not None, "build_map_caches runs as an RQ job"
    client: redis.Redis = job.connection
    store = MapStore(client, prefix)
    caches = MapCaches(client, prefix)
    try:
        info = build_atlases(store, caches, patient_id, version)
    except UnknownPatient:
        log.info("map caches: map gone", extra={"patient": patient_tag(patient_id),
                                                "version": version})
        return {"atlases": 0, "gone": True}
    caches.mark_done(patient_id, version, **info)
    log.info("map caches built", extra={"patient": patient_tag(patient_id), "version": version,
                                        **info})
    return info
