"""Worker settings (``BREATHVL_`` + field name in capitals)."""

from __future__ import annotations

from services.common.settings import JobSettings


class WorkerSettings(JobSettings):
    """What ``python -m services.worker`` reads: ``redis_url`` (the queue) and
    ``log_level`` (:class:`~services.common.settings.CommonSettings`), ``data_dir``
    (the job folders, the gateway's) and ``job_ttl_s`` (when a job folder is removed)
    (:class:`~services.common.settings.JobSettings`). It has no field of its own; the
    job deadline (``BREATHVL_JOB_TIMEOUT_S``) is set by the gateway on each job."""
