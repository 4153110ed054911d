"""The QA job contract between the gateway (which submits jobs, ``/v1/jobs``) and the
worker (which runs them, ``python -m services.worker``); neither imports the other.

A job's files live in ``{data_dir}/jobs/{job_id}/`` (``data_dir`` is shared by the
gateway and the workers, :class:`~services.common.settings.JobSettings`)::

    case/       video.mp4, camera.json, airway.ply, centerline.json,
                and with ground truth poses_gt.tum, labels.jsonl (written by the gateway)
    results/    poses.tum, frames.jsonl, track.json, and with ground truth
                metrics.json and report.html (written by the worker)

The gateway puts :data:`JOB_FUNCTION` on the RQ queue :data:`QUEUE_NAME` with the
arguments ``(job_id, method)``. The RQ job id is the folder name
(:data:`JOB_ID_PATTERN`, a uuid4 in hex). The job's ``meta`` holds what the gateway
reports: ``frames_done``, ``frames_total``, ``error`` (a one-line message when the job
failed), ``notes`` (what was not produced and why) and the submission's
``patient_id``, ``method`` and ``map_version``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

QUEUE_NAME = "breathvl-jobs"
JOB_FUNCTION = "services.worker.jobs.track_job"
"""The dotted name RQ imports on the worker (a string: the gateway never imports it)."""
JOB_ID_PATTERN = r"^[0-9a-f]{32}$"
_JOB_ID = re.compile(JOB_ID_PATTERN)
RESULT_FILES = ("poses.tum", "frames.jsonl", "metrics.json", "track.json", "report.html")
"""Every file a job may produce, in the order they are listed (the report's plots are
embedded in ``report.html``)."""


def is_job_id(job_id: str) -> bool:
    """True for a job id of :data:`JOB_ID_PATTERN` (32 lowercase hex digits)."""
    return isinstance(job_id, str) and _JOB_ID.fullmatch(job_id) is not None


@dataclass(frozen=True)
class JobPaths:
    """Where one job's files live."""

    root: Path

    @classmethod
    def of(cls, data_dir: str | Path, job_id: str) -> JobPaths:
        """``{data_dir}/jobs/{job_id}``; raises ValueError for an invalid job id."""
        if not is_job_id(job_id):  # the id becomes a folder name: never a path
            raise ValueError("invalid job id: it must be 32 lowercase hex digits")
        return cls(Path(data_dir) / "jobs" / job_id)

    @property
    def case(self) -> Path:
        return self.root / "case"

    @property
    def results(self) -> Path:
        return self.root / "results"
