"""``python -m services.worker``: an RQ worker running the gateway's QA jobs and its
maps from CT (:mod:`services.worker.ct_maps`).

Reads ``BREATHVL_REDIS_URL`` and ``BREATHVL_DATA_DIR`` (:class:`WorkerSettings`: the
worker shares the gateway's Redis and data folder) and works on the ``breathvl-maps``
queue (the map cache jobs, :mod:`services.worker.map_caches`) and the ``breathvl-jobs``
queue (QA jobs and maps from CT) until SIGTERM or SIGINT (RQ's warm shutdown: a running job is finished first;
a second signal stops it at once). Each job runs in a forked work horse, killed
after ``BREATHVL_JOB_TIMEOUT_S`` (which the gateway sets on each job), and killed with
the worker when the worker is killed. When it starts and between jobs the worker
retries or fails the jobs of workers that died (:mod:`services.worker.recovery`).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from typing import Any

import redis
from rq import Queue, Worker
from rq.job import Job

from breathvl.thread_pools import limit_thread_pools
from services.common.jobs import (
    JOB_MONITORING_INTERVAL_S,
    QUEUE_NAME,
    RECOVERY_INTERVAL_S,
    WORKER_TTL_S,
)
from services.common.logs import configure_logging
from services.common.map_caches import CACHE_QUEUE
from services.common.settings import load_settings
from services.worker.jobs import remove_expired_jobs
from services.worker.recovery import recover_abandoned_jobs
from services.worker.settings import WorkerSettings

PR_SET_PDEATHSIG = 1


class JobWorker(Worker):
    """RQ's Worker with

    - a registration that expires :data:`~services.common.jobs.WORKER_TTL_S` after the
      last heartbeat, a heartbeat every :data:`JOB_MONITORING_INTERVAL_S` s during a
      job, and maintenance every :data:`RECOVERY_INTERVAL_S` s, which recovers
      abandoned jobs (:func:`recover_abandoned_jobs`) before and after RQ's own
      registry cleanup;
    - a work horse that dies with the worker (Linux ``PR_SET_PDEATHSIG``): a killed
      worker leaves no horse running on, which would race the job's retry;
    - a pub/sub thread that polls every second instead of every 60 s.

    With redis-py 8 the thread, once unsubscribed at shutdown, waits out its whole
    poll interval before RQ's ``join`` returns: an idle worker took up to a minute to
    stop on SIGTERM. Commands sent to the worker (``rq`` stop-job, kill-horse) are
    still received at once while subscribed.
    """

    PUBSUB_POLL_S = 1.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("worker_ttl", WORKER_TTL_S)
        kwargs.setdefault("job_monitoring_interval", JOB_MONITORING_INTERVAL_S)
        kwargs.setdefault("maintenance_interval", RECOVERY_INTERVAL_S)
        super().__init__(*args, **kwargs)
        self.worker_pid = os.getpid()

    def run_maintenance_tasks(self) -> None:
        self._recover_abandoned_jobs()
        super().run_maintenance_tasks()
        # RQ's registry cleanup just above may have failed an abandoned job with a bare
        # AbandonedJobError: it gets its reason now, not one maintenance later
        self._recover_abandoned_jobs()

    def _recover_abandoned_jobs(self) -> None:
        try:
            recover_abandoned_jobs(self.connection)
        except redis.RedisError as e:  # RQ's own maintenance reconnects
            self.log.warning("Worker %s: recovering abandoned jobs failed: %s", self.name, e)

    def main_work_horse(self, job: Job, queue: Queue) -> None:
        _die_with_parent(self.worker_pid)
        super().main_work_horse(job, queue)

    def subscribe(self) -> None:
        self.log.info("Worker %s: subscribing to channel %s", self.name,
                      self.pubsub_channel_name)
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(  # type: ignore[assignment]
            sleep_time=self.PUBSUB_POLL_S, daemon=True,
            exception_handler=self._pubsub_exception_handler)


def _die_with_parent(parent: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux; elsewhere
    nothing); exit at once if the parent is already gone."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:
        os._exit(1)


def main() -> int:
    settings = load_settings(WorkerSettings, "worker")
    log = configure_logging("worker", settings.log_level)
    limit_thread_pools(settings.blas_threads, settings.opencv_threads)
    connection = redis.Redis.from_url(settings.redis_url, socket_connect_timeout=5.0)
    try:
        connection.ping()
    except redis.RedisError as e:
        log.error("redis unreachable", extra={"error": str(e)})
        return 2
    # imported once here, before the work horses fork, instead of once per job
    import breathvl.evaluation.report  # noqa: F401
    import breathvl.semantic.atlas_cache  # noqa: F401
    import breathvl.tracking.run  # noqa: F401
    import services.worker.map_caches  # noqa: F401

    removed = remove_expired_jobs(settings.data_dir, connection, settings.job_ttl_s)
    # the map cache jobs first: they are short, and a session's first frame waits for them
    worker = JobWorker([Queue(CACHE_QUEUE, connection=connection),
                        Queue(QUEUE_NAME, connection=connection)], connection=connection)
    log.info("working", extra={"queue": QUEUE_NAME, "cache_queue": CACHE_QUEUE,
                               "worker": worker.name,
                               "expired_jobs_removed": removed})
    worker.work(logging_level=settings.log_level.upper())
    return 0


if __name__ == "__main__":
    sys.exit(main())
