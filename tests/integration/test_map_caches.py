"""Per-map caches built when a map is stored (services.common.map_caches): the job
is enqueued by the upload, renders the atlas into Redis, and a vlm service then
takes the atlas from there instead of rendering it."""

from __future__ import annotations

import json

import pytest
import redis
from rq import Queue

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.semantic.atlas_cache import atlas_digest
from services.common.map_caches import CACHE_JOB, CACHE_QUEUE, MapCaches, cache_job_id
from services.common.maps import MapStore
from services.vlm.server import SemanticServicer
from services.vlm.settings import VlmSettings
from services.worker.map_caches import build_atlases

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)


@pytest.fixture
def client(redis_url: str) -> redis.Redis:
    c = redis.Redis.from_url(redis_url)
    c.flushdb()
    return c


def test_storing_a_map_enqueues_its_cache_job(client: redis.Redis, small_map: AirwayMap) -> None:
    info = MapStore(client).put("P1", small_map, "blob")
    jobs = Queue(CACHE_QUEUE, connection=client).jobs
    assert [j.id for j in jobs] == [cache_job_id("P1", info.version)]
    assert jobs[0].func_name == CACHE_JOB and jobs[0].args == ("P1", info.version, "breathvl")


def test_the_vlm_takes_the_atlas_the_job_rendered(client: redis.Redis,
                                                  small_map: AirwayMap) -> None:
    store = MapStore(client)
    caches = MapCaches(client)
    caches.remember_camera(K)
    version = store.put("P2", small_map, "blob").version
    done = build_atlases(store, caches, "P2", version)
    # the default bronchoscope and the remembered camera
    assert (done["atlases"], done["kept"]) == (2, 0)
    assert build_atlases(store, caches, "P2", version)["kept"] == 2
    stored = caches.atlas("P2", version, atlas_digest(K, {}))
    assert stored is not None
    servicer = SemanticServicer(VlmSettings(), store)
    backend, cached = servicer._atlas("P2", version, small_map, K, {})
    assert cached
    assert backend._desc.tobytes() == stored  # type: ignore[attr-defined]
    # deleting the patient deletes its caches; the camera list is kept
    store.delete("P2")
    assert not list(client.scan_iter(match="breathvl:map:P2:v*"))
    assert json.loads(client.hget("breathvl:cameras", next(iter(
        client.hkeys("breathvl:cameras"))))) is not None


def test_a_vlm_that_misses_renders_and_stores_for_the_next(client: redis.Redis,
                                                          small_map: AirwayMap) -> None:
    store = MapStore(client)
    version = store.put("P3", small_map, "blob").version
    servicer = SemanticServicer(VlmSettings(), store)
    _, cached = servicer._atlas("P3", version, small_map, K, {})
    assert not cached
    assert MapCaches(client).atlas("P3", version, atlas_digest(K, {})) is not None
    _, cached = SemanticServicer(VlmSettings(), store)._atlas("P3", version, small_map, K, {})
    assert cached
