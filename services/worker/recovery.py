"""Abandoned QA jobs: jobs whose worker died while running them.

When a worker and its work horse are killed together (an OOM kill of the container, a
lost node), nothing is left to mark the job failed: RQ keeps it ``started``, with the
progress it had, until its execution's heartbeat expires and someone runs RQ's
registry cleanup, which fails it with a bare ``AbandonedJobError``. Each worker runs
:func:`recover_abandoned_jobs` when it starts and between jobs
(:class:`~services.worker.__main__.JobWorker`'s maintenance), so that such a job is

- enqueued again, once (:data:`~services.common.jobs.MAX_RETRIES`), with its progress
  reset and ``meta["retries"]`` counted;
- failed with :data:`~services.common.jobs.ABANDONED_ERROR` when it is abandoned again.

A worker is dead when it is no longer registered in Redis, or, on its own host, when
its process is gone (:func:`~services.common.healthcheck.worker_is_alive`). A job RQ's
own cleanup got first (it retries a job :func:`arm_retries` armed, and fails one with
no retries left) is finished off here too: given its reason, or retried if it has a
retry left.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import redis
from rq import Queue, Worker
from rq.exceptions import NoSuchJobError
from rq.job import Job, JobStatus
from rq.job_lifecycle import record_job_failure
from rq.registry import FailedJobRegistry, StartedJobRegistry
from rq.utils import as_text, parse_composite_key

from services.common.healthcheck import worker_is_alive
from services.common.jobs import ABANDONED_ERROR, MAX_RETRIES, QUEUE_NAME

log = logging.getLogger("breathvl.worker")

LOCK_S = 30
"""A job being recovered is locked this long (two workers starting at once)."""
_RQ_ABANDONED = "AbandonedJobError"


@dataclass(frozen=True)
class Recovered:
    """One abandoned job and what was done: ``retried`` (enqueued again) or
    ``failed`` (with :data:`~services.common.jobs.ABANDONED_ERROR`)."""

    job_id: str
    action: Literal["retried", "failed"]
    worker: str
    """The dead worker's name ('' when unknown)."""


def retries_done(job: Job) -> int:
    """How many times ``job`` was enqueued again after its worker died: the larger of
    ``meta["retries"]`` and what RQ's ``retries_left`` says (RQ's cleanup may have
    retried it)."""
    counted = int(job.meta.get("retries", 0) or 0)
    if job.retries_left is not None:
        counted = max(counted, MAX_RETRIES - int(job.retries_left))
    return min(max(counted, 0), MAX_RETRIES)


def arm_retries(job: Job) -> None:
    """At the start of a run (in the work horse): count a retry RQ made, reset the
    progress, and set RQ's ``retries_left`` so that RQ's own cleanup, should it find
    the job abandoned first, retries it instead of failing it."""
    retries = retries_done(job)
    job.retries_left = MAX_RETRIES - retries
    job.connection.hset(job.key, "retries_left", job.retries_left)
    job.meta["retries"] = retries
    job.meta["frames_done"] = 0
    job.meta.pop("error", None)
    job.save_meta()


def disarm_retries(job: Job) -> None:
    """The job failed by itself (an exception, its timeout): RQ must not retry it."""
    job.retries_left = 0
    job.connection.hset(job.key, "retries_left", 0)


def recover_abandoned_jobs(connection: redis.Redis, queue_name: str = QUEUE_NAME,
                           host: str | None = None,
                           now: Callable[[], float] = time.time) -> list[Recovered]:
    """Retry or fail every job of ``queue_name`` whose worker died (see the module).

    Args:
        host: the host this runs on (default this one): a worker of this host is
            dead when its process is.
    Returns:
        What was done, one entry per abandoned job.
    """
    host = host or socket.gethostname()
    queue = Queue(queue_name, connection=connection)
    started = StartedJobRegistry(queue=queue)
    live = {w.name: w for w in Worker.all(connection=connection)}
    expiry: dict[str, float] = {}
    entries: list[tuple[bytes, float]] = connection.zrange(  # type: ignore[assignment]
        started.key, 0, -1, withscores=True)
    for entry, score in entries:
        job_id, _ = parse_composite_key(as_text(entry))
        expiry[job_id] = max(expiry.get(job_id, 0.0), float(score))
    done: list[Recovered] = []
    for job_id, expires in expiry.items():
        try:
            job = Job.fetch(job_id, connection=connection)
        except NoSuchJobError:
            continue
        if job.get_status(refresh=False) != JobStatus.STARTED:
            continue
        worker = live.get(job.worker_name or "")
        if worker is not None and worker_is_alive(worker, host) and expires > now():
            continue
        outcome = _locked(connection, job_id, lambda j: _recover_started(j, queue, started))
        if outcome is not None:
            done.append(Recovered(job_id, outcome, job.worker_name or ""))
    failed = FailedJobRegistry(queue=queue)
    for job_id in failed.get_job_ids(cleanup=False):
        try:
            job = Job.fetch(job_id, connection=connection)
        except NoSuchJobError:
            continue
        if job.meta.get("error") or not _failed_as_abandoned(job):
            continue
        outcome = _locked(connection, job_id, lambda j: _recover_failed(j, failed))
        if outcome is not None:
            done.append(Recovered(job_id, outcome, job.worker_name or ""))
    for r in done:
        log.warning("abandoned job recovered", extra={"job_id": r.job_id, "action": r.action,
                                                      "dead_worker": r.worker})
    return done


def _failed_as_abandoned(job: Job) -> bool:
    result = job.latest_result()
    return result is not None and _RQ_ABANDONED in (result.exc_string or "")


def _locked(connection: redis.Redis, job_id: str,
            act: Callable[[Job], Literal["retried", "failed"] | None]
            ) -> Literal["retried", "failed"] | None:
    """``act`` on a fresh copy of the job while holding its recovery lock (None: another
    worker holds it, or the job is gone)."""
    key = f"breathvl:recover:{job_id}"
    if not connection.set(key, 1, nx=True, ex=LOCK_S):
        return None
    try:
        return act(Job.fetch(job_id, connection=connection))
    except NoSuchJobError:
        return None
    finally:
        connection.delete(key)


def _reset_for_retry(job: Job, retries: int) -> None:
    job.meta["retries"] = retries + 1
    job.meta["frames_done"] = 0
    for k in ("error", "notes"):
        job.meta.pop(k, None)
    job.started_at = job.ended_at = None
    job.retries_left = MAX_RETRIES - retries


def _recover_started(job: Job, queue: Queue, started: StartedJobRegistry
                     ) -> Literal["retried", "failed"] | None:
    if job.get_status() != JobStatus.STARTED:  # finished or recovered meanwhile
        return None
    retries = retries_done(job)
    with job.connection.pipeline() as pipe:
        started.remove_executions(job, pipeline=pipe)
        if retries < MAX_RETRIES:
            _reset_for_retry(job, retries)
            job.retry(queue, pipe)  # RQ's own: retries_left - 1, enqueued at the back
            outcome: Literal["retried", "failed"] = "retried"
        else:
            _fail(job, pipe)
            outcome = "failed"
        pipe.execute()
    return outcome


def _recover_failed(job: Job, failed: FailedJobRegistry
                    ) -> Literal["retried", "failed"] | None:
    if job.get_status() != JobStatus.FAILED or job.meta.get("error"):
        return None
    retries = retries_done(job)
    if retries < MAX_RETRIES:
        _reset_for_retry(job, retries)
        job.retries_left = MAX_RETRIES - retries - 1
        job.save()
        failed.requeue(job)
        return "retried"
    job.meta["error"] = ABANDONED_ERROR
    job.save_meta()
    return "failed"


def _fail(job: Job, pipe: Any) -> None:
    from rq.utils import now as rq_now

    job.meta["error"] = ABANDONED_ERROR
    job.meta["retries"] = MAX_RETRIES
    job.ended_at = rq_now()
    job.retries_left = 0
    job.save(pipeline=pipe)  # the meta with it
    record_job_failure(job, ABANDONED_ERROR, pipe)
