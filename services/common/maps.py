"""Airway maps in Redis, by patient id, versioned.

Keys (``prefix`` defaults to ``breathvl``):

- ``{prefix}:map:{patient}:latest``: the newest version number (int, absent = none);
- ``{prefix}:map:{patient}:v{n}``: the map blob (:func:`breathvl.airway.io.map_to_blob`);
- ``{prefix}:map:{patient}:v{n}:info``: JSON :class:`MapInfo`;
- ``{prefix}:patients``: the set of patient ids with at least one map.

Versions start at 1 and only grow, also across a delete (``...:counter`` is kept),
so that a cache keyed by (patient, version) never serves a deleted map for a new
upload; deleting a patient removes every version.
Maps are validated before they are stored (:func:`store_map` never stores an
invalid map). Storing a version enqueues the job that builds its caches
(:mod:`services.common.map_caches`: the atlas, under ``...:v{n}:atlas:*``), so that
a session's first frame does not wait for them.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import redis

from breathvl.airway.io import map_from_blob, map_to_blob
from breathvl.airway.map import AirwayMap
from services.common.map_caches import MapCaches
from services.common.patients import UnknownPatient, check_patient_id


@dataclass(frozen=True)
class MapInfo:
    """What is known about one stored map version without loading it.

    Attributes:
        patient_id, version: which map.
        created_at: Unix time of the upload, s.
        sha256: of the blob.
        size_bytes: of the blob.
        branches, triangles: the map's size.
        orientation: of the centerline tree (``RAS`` or ``LPS``).
        source: how it was uploaded (``mesh+centerline`` or ``blob``).
    """

    patient_id: str
    version: int
    created_at: float
    sha256: str
    size_bytes: int
    branches: int
    triangles: int
    orientation: str
    source: str


class MapStore:
    """Versioned airway maps in one Redis database."""

    def __init__(self, client: redis.Redis, prefix: str = "breathvl") -> None:
        self.redis = client
        self.prefix = prefix

    def _key(self, patient_id: str, suffix: str) -> str:
        return f"{self.prefix}:map:{patient_id}:{suffix}"

    def put(self, patient_id: str, amap: AirwayMap, source: str) -> MapInfo:
        """Store ``amap`` (already validated) as the patient's next version."""
        check_patient_id(patient_id)
        blob = map_to_blob(amap)
        version = int(self.redis.incr(self._key(patient_id, "counter")))
        info = MapInfo(patient_id=patient_id, version=version, created_at=time.time(),
                       sha256=hashlib.sha256(blob).hexdigest(), size_bytes=len(blob),
                       branches=len(list(amap.tree)), triangles=int(len(amap.mesh.faces)),
                       orientation=str(amap.tree.orientation or ""), source=source)
        pipe = self.redis.pipeline(transaction=True)
        pipe.set(self._key(patient_id, f"v{version}"), blob)
        pipe.set(self._key(patient_id, f"v{version}:info"), json.dumps(asdict(info)))
        pipe.set(self._key(patient_id, "latest"), version)
        pipe.sadd(f"{self.prefix}:patients", patient_id)
        pipe.execute()
        MapCaches(self.redis, self.prefix).enqueue(patient_id, version)
        return info

    def latest_version(self, patient_id: str) -> int:
        """The newest version; raises UnknownPatient."""
        check_patient_id(patient_id)
        v = self.redis.get(self._key(patient_id, "latest"))
        if v is None:
            raise UnknownPatient("no airway map is stored for this patient id")
        return int(v)

    def resolve(self, patient_id: str, version: int = 0) -> int:
        """``version``, or the latest when 0; raises UnknownPatient when absent."""
        if version <= 0:
            return self.latest_version(patient_id)
        if not self.redis.exists(self._key(check_patient_id(patient_id), f"v{version}")):
            raise UnknownPatient(f"airway map version {version} is not stored for this patient")
        return version

    def info(self, patient_id: str, version: int = 0) -> MapInfo:
        v = self.resolve(patient_id, version)
        raw = self.redis.get(self._key(patient_id, f"v{v}:info"))
        if raw is None:
            raise UnknownPatient(f"airway map version {v} has no info record")
        return MapInfo(**json.loads(raw))

    def versions(self, patient_id: str) -> list[MapInfo]:
        """Every stored version of a patient, oldest first (empty when none)."""
        check_patient_id(patient_id)
        keys = sorted(
            (k.decode() if isinstance(k, bytes) else k
             for k in self.redis.scan_iter(match=self._key(patient_id, "v*:info"))),
            key=lambda k: int(k.rsplit(":", 2)[-2][1:]))
        out = []
        for k in keys:
            raw = self.redis.get(k)
            if raw is not None:
                out.append(MapInfo(**json.loads(raw)))
        return out

    def get(self, patient_id: str, version: int = 0) -> tuple[AirwayMap, int]:
        """The map and its version; raises UnknownPatient."""
        v = self.resolve(patient_id, version)
        blob = self.redis.get(self._key(patient_id, f"v{v}"))
        if blob is None:
            raise UnknownPatient(f"airway map version {v} is not stored for this patient")
        return map_from_blob(bytes(blob)), v  # type: ignore[arg-type]

    def blob(self, patient_id: str, version: int = 0) -> tuple[bytes, int]:
        """The stored blob itself (for download)."""
        v = self.resolve(patient_id, version)
        blob = self.redis.get(self._key(patient_id, f"v{v}"))
        if blob is None:
            raise UnknownPatient(f"airway map version {v} is not stored for this patient")
        return bytes(blob), v  # type: ignore[arg-type]

    def patients(self) -> list[str]:
        ids = self.redis.smembers(f"{self.prefix}:patients")
        return sorted(i.decode() if isinstance(i, bytes) else str(i) for i in ids)

    def delete(self, patient_id: str) -> int:
        """Remove every version; returns how many were removed; UnknownPatient if none."""
        check_patient_id(patient_id)
        counter = self._key(patient_id, "counter")
        keys = [k for k in self.redis.scan_iter(match=self._key(patient_id, "*"))
                if (k.decode() if isinstance(k, bytes) else k) != counter]
        versions = [k for k in keys if (k.decode() if isinstance(k, bytes) else k).endswith(":info")]
        if not keys:
            raise UnknownPatient("no airway map is stored for this patient id")
        pipe = self.redis.pipeline(transaction=True)
        for k in keys:
            pipe.delete(k)
        pipe.srem(f"{self.prefix}:patients", patient_id)
        pipe.execute()
        return len(versions)


class RecentVersions:
    """:meth:`MapStore.resolve` for calls made once per frame: an explicit version
    found in Redis is trusted for ``ttl_s`` before it is looked up again (the
    registration and vlm services otherwise asked Redis on every frame). A map
    deleted meanwhile is refused at most ``ttl_s`` late; version 0 (the latest) is
    always looked up."""

    MAX_ENTRIES = 1024

    def __init__(self, store: MapStore, ttl_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.store = store
        self.ttl_s = ttl_s
        self.clock = clock
        self._seen: dict[tuple[str, int], float] = {}

    def resolve(self, patient_id: str, version: int = 0) -> int:
        if version > 0:
            seen = self._seen.get((patient_id, version))
            if seen is not None and self.clock() - seen < self.ttl_s:
                return version
        v = self.store.resolve(patient_id, version)
        if version > 0:
            if len(self._seen) >= self.MAX_ENTRIES:
                self._seen.clear()
            self._seen[(patient_id, version)] = self.clock()
        return v

