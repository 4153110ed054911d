"""QA jobs: track an uploaded case folder on an RQ worker.

The job contract (queue, job function, folder layout, result files, job ids, meta
keys) is in :mod:`services.common.jobs`, shared with the gateway that submits them;
this module runs them (:func:`track_job`) and removes expired job folders.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import redis
from rq import get_current_job
from rq.exceptions import NoSuchJobError
from rq.job import Job

from breathvl.errors import BreathVLError
from breathvl.tracking.methods import DEFAULT_METHOD
from services.common.jobs import RESULT_FILES, JobPaths, is_job_id
from services.worker.recovery import arm_retries, disarm_retries
from services.worker.settings import WorkerSettings

PROGRESS_EVERY = 10
"""Progress is saved into the job's meta every this many frames (and on the last)."""

log = logging.getLogger("breathvl.worker")


class ProgressRecorder:
    """``on_frame`` callback of :func:`breathvl.tracking.run.track_case` that writes
    ``frames_done`` / ``frames_total`` into the job's meta, every
    :data:`PROGRESS_EVERY` frames, on the first and on the last (``job`` None: off)."""

    def __init__(self, job: Any | None, every: int = PROGRESS_EVERY) -> None:
        self.job = job
        self.every = every
        self.saves = 0

    def __call__(self, done: int, total: int) -> None:
        if self.job is None:
            return
        if done == 1 or done % self.every == 0 or done >= total:
            self.job.meta["frames_done"] = int(done)
            self.job.meta["frames_total"] = int(total)
            self.job.save_meta()
            self.saves += 1

    def finish(self, frames: int) -> None:
        if self.job is not None:
            self.job.meta["frames_done"] = self.job.meta["frames_total"] = int(frames)
            self.job.save_meta()


def _strip(message: str, root: Path) -> str:
    """A message without the server's folder layout (``.../jobs/<id>/case/x`` -> ``case/x``)."""
    return message.replace(f"{root}/", "").replace(str(root), ".")


def track_job(job_id: str, method: str = DEFAULT_METHOD,
              data_dir: str | None = None) -> dict[str, Any]:
    """Track ``{data_dir}/jobs/{job_id}/case`` with ``method`` (replay schedule, the
    library's defaults: the same results as ``breathvl track``), write
    ``report.html`` when the case has ground truth (as ``breathvl report``), and
    keep the progress in the job's meta.

    Before it starts, job folders past ``BREATHVL_JOB_TTL_S`` are removed
    (:func:`remove_expired_jobs`), the results of an earlier, abandoned run are
    removed and the job is armed for one retry should its worker die
    (:func:`~services.worker.recovery.arm_retries`); a job that fails by itself is
    not retried.

    Args:
        data_dir: default ``BREATHVL_DATA_DIR`` (:class:`WorkerSettings`).
    Returns:
        ``{"frames", "fps", "results", "tracking_states"}`` (RQ keeps it as the job's
        result; ``tracking_states``: frames per state, None when the method does not
        estimate it).
    Raises:
        Whatever tracking raised; its one-line message is saved as ``meta["error"]``.
    """
    from breathvl.tracking.run import TrackOptions, track_case

    settings = WorkerSettings()
    root = Path(data_dir) if data_dir is not None else settings.data_dir
    paths = JobPaths.of(root, job_id)
    job = get_current_job()
    if job is not None:
        remove_expired_jobs(root, job.connection, settings.job_ttl_s)
        arm_retries(job)
    shutil.rmtree(paths.results, ignore_errors=True)  # an abandoned run's partial files
    progress = ProgressRecorder(job)
    notes: list[str] = []
    t0 = time.perf_counter()
    try:
        summary = track_case(paths.case, paths.results, TrackOptions(method=method),
                             on_frame=progress)
        if summary.metrics is None:
            notes.append("the case has no ground truth: metrics.json and report.html "
                         "are not produced")
        else:
            try:
                _write_report(paths)
            except BreathVLError as e:
                notes.append(f"report.html not written: {_strip(str(e), paths.root)}")
    except Exception as e:
        message = _strip(str(e), paths.root) if isinstance(e, BreathVLError) else (
            f"{type(e).__name__}: {_strip(str(e), paths.root)}")
        if job is not None:
            disarm_retries(job)
            job.meta["error"] = message
            job.save_meta()
        log.warning("job failed", extra={"job_id": job_id, "error": type(e).__name__})
        raise
    progress.finish(summary.frames)
    if job is not None:
        job.meta["notes"] = notes
        job.save_meta()
    results = [n for n in RESULT_FILES if (paths.results / n).is_file()]
    log.info("job done", extra={"job_id": job_id, "method": method, "frames": summary.frames,
                                "fps": round(summary.fps, 2),
                                "wall_s": round(time.perf_counter() - t0, 2)})
    return {"frames": summary.frames, "fps": summary.fps, "results": results,
            "tracking_states": summary.tracking_states}


def _write_report(paths: JobPaths) -> None:
    """``report.html`` of the results against the case, as ``breathvl report`` does."""
    from breathvl.evaluation.report import write_report
    from breathvl.io.case import read_case, read_result
    from breathvl.metrics.evaluate import evaluate

    case = read_case(paths.case)
    result = read_result(paths.results)
    write_report(case, result, evaluate(case, result), paths.results / "report.html")


def remove_expired_jobs(data_dir: str | Path, connection: redis.Redis, ttl_s: float,
                        now: Callable[[], float] = time.time) -> int:
    """Delete job folders older than ``ttl_s`` whose RQ job is gone from Redis (expired
    after its ``result_ttl`` / ``failure_ttl``); returns how many were removed."""
    jobs = Path(data_dir) / "jobs"
    if not jobs.is_dir():
        return 0
    removed = 0
    for d in jobs.iterdir():
        if not d.is_dir() or not is_job_id(d.name) or now() - d.stat().st_mtime < ttl_s:
            continue
        try:
            Job.fetch(d.name, connection=connection)
            continue
        except NoSuchJobError:
            pass
        shutil.rmtree(d, ignore_errors=True)
        removed += 1
    return removed
