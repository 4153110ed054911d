"""QA jobs whose worker dies, and readiness without a worker: a real redis-server and
real workers (``python -m services.worker``) killed with SIGKILL mid-job.

Jobs are put on the queue as the gateway does (the contract of
services/common/jobs.py: a case folder under ``data_dir/jobs/<id>/case``, then
``track_job(job_id, method)``) on the shared 45-frame phantom case of
tests/conftest.py. About 60 s on a quiet 2-core machine (three partial runs and one
whole one, six worker starts).
"""

from __future__ import annotations

import os
import shutil
import signal
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient
from rq import Queue
from rq.job import Job

from breathvl.io.tum import read_tum
from services.common.grpc_server import start_server
from services.common.jobs import ABANDONED_ERROR, JOB_FUNCTION, QUEUE_NAME, JobPaths
from services.gateway.rest import create_app
from services.gateway.settings import GatewaySettings
from tests.stack.processes import ServiceProcess

pytestmark = pytest.mark.slow
TOKEN = "r" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("data")


@pytest.fixture
def conn(redis_url: str) -> Iterator[redis.Redis]:
    client = redis.Redis.from_url(redis_url)
    client.flushdb()  # each test starts with no job and no worker registered
    yield client
    client.close()


@pytest.fixture
def worker(redis_url: str, data_dir: Path, tmp_path: Path) -> Iterator[ServiceProcess]:
    """A worker, not started; stopped (or killed) after the test."""
    proc = ServiceProcess("worker", env={"BREATHVL_REDIS_URL": redis_url,
                                         "BREATHVL_DATA_DIR": str(data_dir)},
                          logdir=tmp_path / "logs")
    try:
        yield proc
    finally:
        proc.stop()


def submit(conn: redis.Redis, data_dir: Path, case: Path) -> str:
    """What POST /v1/jobs does once the upload is checked."""
    job_id = uuid.uuid4().hex
    shutil.copytree(case, JobPaths.of(data_dir, job_id).case)
    Queue(QUEUE_NAME, connection=conn).enqueue_call(
        JOB_FUNCTION, args=(job_id, "breath-vl"), timeout=600, result_ttl=600,
        failure_ttl=600, job_id=job_id,
        meta={"patient_id": "P-recovery", "method": "breath-vl", "map_version": 1,
              "frames_done": 0, "frames_total": 45})
    return job_id


def job_state(conn: redis.Redis, job_id: str) -> tuple[str, dict[str, Any]]:
    job = Job.fetch(job_id, connection=conn)
    status = job.get_status()
    return (status.value if status is not None else "?"), job.meta


def wait_for(conn: redis.Redis, job_id: str, done: Any, what: str,
             timeout: float = 300.0) -> tuple[str, dict[str, Any]]:
    deadline = time.monotonic() + timeout
    state = job_state(conn, job_id)
    while time.monotonic() < deadline:
        state = job_state(conn, job_id)
        if done(*state):
            return state
        time.sleep(0.1)
    raise AssertionError(f"job {job_id}: not {what} after {timeout} s: {state}")


def running(retries: int) -> Any:
    return lambda status, meta: (status == "started" and meta.get("retries", 0) == retries
                                 and meta.get("frames_done", 0) >= 1)


def children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z"


def kill_worker_and_horse(worker: ServiceProcess) -> list[int]:
    """SIGKILL the worker and its work horse together (an OOM kill, a lost node)."""
    assert worker.proc is not None
    horses = children(worker.proc.pid)
    worker.kill()
    for pid in horses:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return horses


def test_a_job_abandoned_by_a_killed_worker_is_retried_and_finishes(
        conn: redis.Redis, worker: ServiceProcess, data_dir: Path,
        tracking_case: Path) -> None:
    """The bug: after the worker and its horse were killed the job said `started,
    N/45 frames` until its timeout. The next worker retries it from frame 0.

    Only the worker is killed here: its horse must die with it (PR_SET_PDEATHSIG), not
    run on and race the retry."""
    job_id = submit(conn, data_dir, tracking_case)
    worker.start()
    _, meta = wait_for(conn, job_id, running(0), "running")
    assert worker.proc is not None
    horses = children(worker.proc.pid)
    assert horses, "the job runs in a forked work horse"
    worker.kill()  # the worker alone
    deadline = time.monotonic() + 10
    while not all(gone(p) for p in horses) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(gone(p) for p in horses), "the work horse outlived its worker"
    assert job_state(conn, job_id)[0] == "started"  # nothing else will ever change it
    worker.start()
    status, meta = wait_for(conn, job_id, lambda s, m: s in ("finished", "failed"),
                            "finished")
    assert status == "finished", meta
    assert meta["retries"] == 1
    assert meta["frames_done"] == meta["frames_total"] == 45
    assert "error" not in meta
    results = JobPaths.of(data_dir, job_id).results
    _, poses = read_tum(results / "poses.tum")
    assert len(poses) == 45


def test_a_job_abandoned_twice_fails_with_the_reason(
        conn: redis.Redis, worker: ServiceProcess, data_dir: Path,
        tracking_case: Path) -> None:
    job_id = submit(conn, data_dir, tracking_case)
    worker.start()
    wait_for(conn, job_id, running(0), "running")
    kill_worker_and_horse(worker)
    worker.start()
    _, meta = wait_for(conn, job_id, running(1), "running again")
    assert meta["frames_done"] < 45, "its progress was reset for the retry"
    kill_worker_and_horse(worker)
    worker.start()
    # RQ's own registry cleanup, when the new worker starts, may fail the job first
    # with a bare AbandonedJobError; the recovery then gives it its reason
    status, meta = wait_for(conn, job_id,
                            lambda s, m: s != "started" and (s != "failed" or "error" in m),
                            "failed with its reason")
    assert status == "failed"
    assert meta["error"] == ABANDONED_ERROR == "worker died while running the job; retried once"
    assert meta["retries"] == 1


# ---- readiness -------------------------------------------------------------------
@pytest.fixture(scope="module")
def grpc_ok() -> Iterator[str]:
    """A gRPC server answering SERVING for perception, registration and vlm."""
    server = start_server("127.0.0.1", 0, lambda s: None, [])
    try:
        yield f"127.0.0.1:{server.port}"
    finally:
        server.stop(0)


def wait_registered(conn: redis.Redis, timeout: float = 120.0) -> None:
    from services.common.healthcheck import check_job_workers

    deadline = time.monotonic() + timeout
    while not check_job_workers(conn)[0]:
        assert time.monotonic() < deadline, "the worker did not register"
        time.sleep(0.1)


def gateway(redis_url: str, data_dir: Path, target: str) -> TestClient:
    return TestClient(create_app(GatewaySettings(
        redis_url=redis_url, api_token=TOKEN, api_token_file=None, data_dir=data_dir,
        perception_target=target, registration_target=target, vlm_target=target)))


def test_readyz_stays_ready_but_says_jobs_cannot_run_without_a_live_worker(
        conn: redis.Redis, worker: ServiceProcess, redis_url: str, data_dir: Path,
        grpc_ok: str) -> None:
    """The bug: /readyz was green with no worker, and queued jobs waited forever."""
    with gateway(redis_url, data_dir, grpc_ok) as c:
        r = c.get("/readyz")
        assert r.status_code == 200, r.text  # Track and the map routes work
        doc = r.json()
        assert doc["status"] == "ready"
        assert doc["jobs"].startswith("unavailable: no live worker on queue breathvl-jobs")
        worker.start()
        wait_registered(conn)
        doc = c.get("/readyz").json()
        assert doc["jobs"] == "ok" and doc["status"] == "ready"
        worker.kill()  # its registration in Redis outlives it (RQ's TTL)
        doc = c.get("/readyz").json()
        assert doc["jobs"].startswith("unavailable: no live worker"), doc
        assert "1 registered, none alive" in doc["jobs"]


def test_readyz_jobs_names_redis_when_redis_is_down(data_dir: Path, grpc_ok: str) -> None:
    from tests.stack.processes import free_port

    with gateway(f"redis://127.0.0.1:{free_port()}/0", data_dir, grpc_ok) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        assert r.json()["jobs"].startswith("unavailable: the job queue (Redis) does not answer")
