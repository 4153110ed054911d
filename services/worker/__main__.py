"""``python -m services.worker``: an RQ worker running the gateway's QA jobs.

Reads ``BREATHVL_REDIS_URL`` and ``BREATHVL_DATA_DIR`` (:class:`WorkerSettings`: the
worker shares the gateway's Redis and data folder) and works on the ``breathvl-jobs``
queue until SIGTERM or SIGINT (RQ's warm shutdown: a running job is finished first;
a second signal stops it at once). Each job runs in a forked work horse, killed
after ``BREATHVL_JOB_TIMEOUT_S`` (which the gateway sets on each job).
"""

from __future__ import annotations

import sys

import redis
from rq import Queue, Worker

from services.common.jobs import QUEUE_NAME
from services.common.logs import configure_logging
from services.worker.jobs import remove_expired_jobs
from services.worker.settings import WorkerSettings


class JobWorker(Worker):
    """RQ's Worker with a pub/sub thread that polls every second instead of every 60 s.

    With redis-py 8 the thread, once unsubscribed at shutdown, waits out its whole
    poll interval before RQ's ``join`` returns: an idle worker took up to a minute to
    stop on SIGTERM. Commands sent to the worker (``rq`` stop-job, kill-horse) are
    still received at once while subscribed.
    """

    PUBSUB_POLL_S = 1.0

    def subscribe(self) -> None:
        self.log.info("Worker %s: subscribing to channel %s", self.name,
                      self.pubsub_channel_name)
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(  # type: ignore[assignment]
            sleep_time=self.PUBSUB_POLL_S, daemon=True,
            exception_handler=self._pubsub_exception_handler)


def main() -> int:
    settings = WorkerSettings()
    log = configure_logging("worker", settings.log_level)
    connection = redis.Redis.from_url(settings.redis_url, socket_connect_timeout=5.0)
    try:
        connection.ping()
    except redis.RedisError as e:
        log.error("redis unreachable", extra={"error": str(e)})
        return 2
    # imported once here, before the work horses fork, instead of once per job
    import breathvl.evaluation.report  # noqa: F401
    import breathvl.tracking.run  # noqa: F401

    removed = remove_expired_jobs(settings.data_dir, connection, settings.job_ttl_s)
    worker = JobWorker([Queue(QUEUE_NAME, connection=connection)], connection=connection)
    log.info("working", extra={"queue": QUEUE_NAME, "worker": worker.name,
                               "expired_jobs_removed": removed})
    worker.work(logging_level=settings.log_level.upper())
    return 0


if __name__ == "__main__":
    sys.exit(main())
