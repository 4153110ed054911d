"""Progress bars on stderr (:mod:`breathvl.progress`: tqdm on a terminal, a line every
few seconds otherwise): frames answered per second and the current branch for ``track``,
frames done for ``jobs wait``. Warnings are written above the bar."""

from __future__ import annotations

import sys
from typing import Any

from breathvl.progress import progress_bar, write
from breathvl_client.results import TrackCollector


class TrackBar:
    """The ``track`` bar: answered frames of ``total``, rate in frames/s, branch,
    drops and whether semantic proposals are available."""

    def __init__(self, total: int | None, desc: str = "track", enabled: bool = True) -> None:
        self._bar = progress_bar(total=total or None, desc=desc, unit="frame", file=sys.stderr,
                                 dynamic_ncols=True, disable=not enabled, smoothing=0.1)
        self._enabled = enabled

    def answered(self, collector: TrackCollector) -> None:
        postfix: dict[str, Any] = {"branch": collector.branch or "-"}
        if collector.dropped:
            postfix["drops"] = collector.dropped
        if collector.rejected:
            postfix["errors"] = collector.rejected
        session = collector.session
        if session is not None and not session["semantic_available"]:
            postfix["semantic"] = "off"
        self._bar.set_postfix(postfix, refresh=False)
        self._bar.update(1)

    def warn(self, message: str) -> None:
        write(message, file=sys.stderr)

    def close(self) -> None:
        self._bar.close()


class JobBar:
    """The ``jobs wait`` bar: frames done of frames total, and the job's state."""

    def __init__(self, desc: str, enabled: bool = True) -> None:
        self._bar = progress_bar(total=None, desc=desc, unit="frame", file=sys.stderr,
                                 dynamic_ncols=True, disable=not enabled)

    def update(self, job: dict[str, Any]) -> None:
        progress = job.get("progress") or {}
        total, done = progress.get("frames_total"), progress.get("frames_done")
        if isinstance(total, int) and total > 0 and self._bar.total != total:
            self._bar.total = total
        if isinstance(done, int) and done >= self._bar.n:
            self._bar.update(done - self._bar.n)
        self._bar.set_postfix({"status": job.get("status", "?")}, refresh=True)

    def close(self) -> None:
        self._bar.close()
