"""Per-map caches built when a map is stored (services.common.map_caches): the job
is enqueued by the upload, renders the atlas into Redis, and a vlm service then
takes the atlas from there instead of rendering it."""

from __future__ import annotations

import json
import threading
import time

import pytest
import redis
from rq import Queue
from rq.job import Job, JobStatus

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.semantic.atlas import AtlasBackend
from breathvl.semantic.atlas_cache import atlas_digest, descriptors_to_bytes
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


def test_a_vlm_waits_for_the_atlas_its_cache_job_is_rendering(client: redis.Redis,
                                                              small_map: AirwayMap) -> None:
    """A session opened right after the upload: a worker's job renders the atlas of a
    camera it knows; the vlm takes the job's atlas when it is stored instead of
    rendering the same views beside it."""
    store = MapStore(client)
    caches = MapCaches(client)
    caches.remember_camera(K)
    version = store.put("P4", small_map, "blob").version
    assert caches.state("P4", version) == "none"  # queued, but no worker runs it
    job = Job.fetch(cache_job_id("P4", version), connection=client)
    job.set_status(JobStatus.STARTED)  # a worker takes it: it renders the known cameras
    assert caches.state("P4", version) == "building"
    digest = atlas_digest(K, {})
    rendered = descriptors_to_bytes(AtlasBackend(small_map, K))

    def job() -> None:
        time.sleep(0.5)
        caches.put_atlas("P4", version, digest, rendered)
        caches.mark_done("P4", version, atlases=1)

    writer = threading.Thread(target=job)
    t0 = time.monotonic()  # before the writer starts: a late t0 would shorten the wait seen
    writer.start()
    backend, cached = SemanticServicer(VlmSettings(), store)._atlas("P4", version, small_map,
                                                                   K, {})
    writer.join()
    assert cached and time.monotonic() - t0 >= 0.5
    assert backend._desc.tobytes() == rendered  # type: ignore[attr-defined]
    assert caches.state("P4", version) == "done"


@pytest.mark.parametrize("job", ["queued, no worker", "gone"])
def test_a_vlm_renders_itself_when_no_worker_runs_the_cache_job(
        client: redis.Redis, small_map: AirwayMap, job: str) -> None:
    store = MapStore(client)
    caches = MapCaches(client)
    caches.remember_camera(K)
    version = store.put("P5", small_map, "blob").version
    if job == "gone":  # failed, expired
        Queue(CACHE_QUEUE, connection=client).empty()
        client.delete(f"rq:job:{cache_job_id('P5', version)}")
    assert caches.state("P5", version) == "none"
    settings = VlmSettings(atlas_wait_s=120.0)
    t0 = time.monotonic()
    _, cached = SemanticServicer(settings, store)._atlas("P5", version, small_map, K, {})
    assert not cached and time.monotonic() - t0 < 60.0  # rendered, not waited for
