"""Per-map caches in Redis, next to the map, built when the map is stored.

A session's first frame used to wait for the vlm service to render the patient's
atlas (seconds per map and camera). Now :meth:`MapStore.put` enqueues a job on the
:data:`CACHE_QUEUE` queue (id ``map-caches-<patient tag>-v<n>``: one per map version; no patient id in a
job id or description, which RQ logs);
a worker runs :func:`services.worker.map_caches.build_map_caches`, which renders the
atlas for every camera a session has used (:meth:`MapCaches.cameras`, and the
default bronchoscope) and stores the descriptors here, where every vlm replica
finds them. A vlm service that misses (a new camera, a job not done yet) renders
the atlas itself and stores it too.

Keys (``prefix`` as the map store's):

- ``{prefix}:map:{patient}:v{n}:atlas:{digest}``: the atlas descriptors
  (:mod:`breathvl.semantic.atlas_cache`), little-endian float32, expiring
  :data:`ATLAS_TTL_S` after their last use;
- ``{prefix}:map:{patient}:v{n}:caches``: JSON ``{"state": "done", "atlases": k,
  "build_ms": t}`` once the version's job has finished;
- ``{prefix}:cameras``: hash digest -> camera JSON (:meth:`Intrinsics.to_dict`),
  the cameras sessions have opened with.

The map keys live under the map's own prefix, so deleting a patient deletes them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from typing import Any, Literal

import redis

from breathvl.geometry import Intrinsics
from services.common.patients import patient_tag

CACHE_QUEUE = "breathvl-maps"
"""The RQ queue of the cache jobs (workers take it before the QA jobs' queue)."""
CACHE_JOB = "services.worker.map_caches.build_map_caches"
CACHE_JOB_TIMEOUT_S = 600
MAX_CAMERAS = 16
CacheState = Literal["done", "building", "queued", "none"]
QUEUED_STATES = ("queued", "deferred", "scheduled")
"""The cache job's RQ states before a worker runs it."""
"""Cameras a cache job renders for at most."""
ATLAS_TTL_S = 14 * 24 * 3600
"""An atlas not used for this long expires (each read renews it): about 50 MB per map
version and camera for the bench's phantoms (the views scale with the airway's
length), so Redis does not keep every old version's atlas. An expired one is
rendered again by the vlm service that misses it."""

log = logging.getLogger("breathvl.maps")


def camera_digest(k: Intrinsics) -> str:
    return hashlib.sha256(json.dumps(k.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def cache_job_id(patient_id: str, version: int) -> str:
    """The version's cache job id: the patient by its tag, since RQ logs job ids (and
    a patient id never goes into a log line)."""
    return f"map-caches-{patient_tag(patient_id)}-v{version}"


class MapCaches:
    """The per-map caches of one Redis database (the map store's)."""

    def __init__(self, client: redis.Redis, prefix: str = "breathvl") -> None:
        self.redis = client
        self.prefix = prefix

    def _key(self, patient_id: str, version: int, suffix: str) -> str:
        return f"{self.prefix}:map:{patient_id}:v{version}:{suffix}"

    # -- the atlas -------------------------------------------------------------
    def atlas(self, patient_id: str, version: int, digest: str) -> bytes | None:
        """The stored atlas descriptors (their TTL renewed), None when absent."""
        key = self._key(patient_id, version, f"atlas:{digest}")
        pipe = self.redis.pipeline(transaction=False)
        pipe.get(key)
        pipe.expire(key, ATLAS_TTL_S)
        data, _ = pipe.execute()
        return None if data is None else bytes(data)

    def put_atlas(self, patient_id: str, version: int, digest: str, data: bytes) -> None:
        """Store an atlas (for ATLAS_TTL_S), unless the map version is gone (deleted
        meanwhile)."""
        if self.redis.exists(f"{self.prefix}:map:{patient_id}:v{version}"):
            self.redis.set(self._key(patient_id, version, f"atlas:{digest}"), data,
                           ex=ATLAS_TTL_S)

    # -- cameras ----------------------------------------------------------------
    def remember_camera(self, k: Intrinsics) -> None:
        self.redis.hsetnx(f"{self.prefix}:cameras", camera_digest(k), json.dumps(k.to_dict()))

    def cameras(self) -> list[Intrinsics]:
        """The default bronchoscope and every camera remembered (at most MAX_CAMERAS)."""
        out = {camera_digest(k): k for k in [Intrinsics.default_bronchoscope()]}
        raw = self.redis.hgetall(f"{self.prefix}:cameras")
        for digest, doc in sorted(raw.items()):
            if len(out) >= MAX_CAMERAS:
                break
            try:
                k = Intrinsics.from_dict(json.loads(doc))
            except (ValueError, KeyError, TypeError):
                continue
            out.setdefault(digest.decode() if isinstance(digest, bytes) else str(digest), k)
        return list(out.values())

    # -- the job ----------------------------------------------------------------
    def mark_done(self, patient_id: str, version: int, **info: Any) -> None:
        self.redis.set(self._key(patient_id, version, "caches"),
                       json.dumps({"state": "done", **info}), ex=ATLAS_TTL_S)

    def done(self, patient_id: str, version: int) -> bool:
        return self.redis.exists(self._key(patient_id, version, "caches")) > 0

    def state(self, patient_id: str, version: int) -> CacheState:
        """``done`` (the cache job finished), ``building`` (a worker runs it now),
        ``queued`` (it waits for a live worker) or ``none`` (no job, or no live worker
        to run it: it failed, expired or was never enqueued; a vlm service renders
        what it misses)."""
        if self.done(patient_id, version):
            return "done"
        status = self._job_status(patient_id, version)
        if status == "started":
            return "building"
        if status in QUEUED_STATES:
            from services.common.healthcheck import check_job_workers

            alive, _ = check_job_workers(self.redis, CACHE_QUEUE)
            return "queued" if alive else "none"
        return "none"

    def _job_status(self, patient_id: str, version: int) -> str | None:
        """The RQ status of the version's cache job, None when there is none."""
        from rq.exceptions import NoSuchJobError
        from rq.job import Job

        try:
            job = Job.fetch(cache_job_id(patient_id, version), connection=self.redis)
        except NoSuchJobError:
            return None
        status = job.get_status()
        return str(getattr(status, "value", status))

    def wait_atlas(self, patient_id: str, version: int, digest: str, timeout_s: float,
                   poll_s: float = 0.1) -> bytes | None:
        """The atlas the version's cache job is rendering right now, once it is
        stored: a vlm replica that misses it while a worker runs the job waits instead
        of rendering the same views beside it (on a small machine both would take
        twice as long). None when the job is not running (queued behind others, done,
        failed, no worker) or ``timeout_s`` passed: the caller renders."""
        deadline = time.monotonic() + timeout_s
        while True:
            data = self.atlas(patient_id, version, digest)
            if data is not None:
                return data
            if self._job_status(patient_id, version) != "started" \
                    or time.monotonic() >= deadline:
                return None
            time.sleep(poll_s)

    def enqueue(self, patient_id: str, version: int) -> None:
        """Enqueue the version's cache job; a failure is logged, never raised (the
        map is stored: a vlm service renders what it misses)."""
        try:
            from rq import Queue

            Queue(CACHE_QUEUE, connection=self.redis).enqueue(
                CACHE_JOB, patient_id, version, self.prefix,
                job_id=cache_job_id(patient_id, version), job_timeout=CACHE_JOB_TIMEOUT_S,
                description=f"map caches {patient_tag(patient_id)} v{version}",
                result_ttl=3600, failure_ttl=24 * 3600)
        except Exception as e:  # noqa: BLE001 - the upload succeeded; say why no job
            log.warning("map cache job not enqueued", extra={"error": str(e)})


def caches_done(client: redis.Redis, patient_id: str, version: int,
                prefix: str = "breathvl") -> bool:
    """Whether the version's cache job has finished (for benchmarks and tests)."""
    return MapCaches(client, prefix).done(patient_id, version)
