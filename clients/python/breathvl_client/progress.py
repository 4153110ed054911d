"""Progress bars on stderr: a tqdm bar on a terminal, a plain line every few seconds
(and one at the end) in a log file, a pipe or CI, where a tqdm bar would redraw
itself thousands of times on one line. The ``track`` bar counts frames answered,
their rate and the current branch; the ``jobs wait`` bar frames done. Warnings are
written above the bar."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol, TextIO

from tqdm import tqdm

from breathvl_client.results import TrackCollector

LINE_INTERVAL_S = 5.0
"""Seconds between two lines of a bar that is not on a terminal."""


class Bar(Protocol):
    n: float
    total: float | None

    def update(self, n: float = 1) -> bool | None: ...

    def set_postfix(self, ordered_dict: Mapping[str, Any] | None = None,
                    refresh: bool = True) -> None: ...

    def close(self) -> None: ...


def _is_terminal(stream: object) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty()) if isatty is not None else False
    except (ValueError, OSError):  # closed, or detached
        return False


def progress_bar(desc: str, total: float | None, unit: str, enabled: bool,
                 file: TextIO | None = None, **tqdm_kwargs: Any) -> Bar:
    """tqdm (with ``tqdm_kwargs``) on a terminal or when disabled, else a
    :class:`LineProgress`."""
    stream = sys.stderr if file is None else file
    if not enabled or _is_terminal(stream):
        bar: Bar = tqdm(desc=desc, total=total, unit=unit, disable=not enabled, file=stream,
                        **tqdm_kwargs)
        return bar
    return LineProgress(desc=desc, total=total, unit=unit, file=stream)


def write(message: str, file: TextIO | None = None) -> None:
    """A line on ``file`` (default stderr) that does not break a tqdm bar there."""
    tqdm.write(message, file=sys.stderr if file is None else file)


class LineProgress:
    """Plain lines such as ``track fam: 120/300 frame (40%), 24.1 frame/s, 5.0 s,
    branch=RMB``: one at most every ``interval_s`` while it advances, and a last
    one when it closes."""

    def __init__(self, desc: str, total: float | None, unit: str, file: TextIO,
                 interval_s: float = LINE_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.desc, self.total, self.unit, self.file = desc, total, unit, file
        self.interval_s = interval_s
        self.n: float = 0
        self.postfix = ""
        self._clock = clock
        self._start = self._last_line = clock()
        self._closed = False

    def update(self, n: float = 1) -> bool | None:
        self.n += n
        now = self._clock()
        if not self._closed and now - self._last_line >= self.interval_s:
            self._write(now)
            return True
        return None

    def set_postfix(self, ordered_dict: Mapping[str, Any] | None = None,
                    refresh: bool = True) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in (ordered_dict or {}).items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._write(self._clock(), final=True)

    def line(self, now: float, final: bool = False) -> str:
        elapsed = now - self._start
        count = _num(self.n)
        if self.total:
            count += f"/{_num(self.total)} {self.unit} ({100.0 * self.n / self.total:.0f}%)"
        else:
            count += f" {self.unit}"
        rate = f"{self.n / elapsed:.1f} {self.unit}/s" if elapsed > 0 else f"- {self.unit}/s"
        parts = [count, rate, f"{elapsed:.1f} s" + (" (done)" if final else "")]
        if self.postfix:
            parts.append(self.postfix)
        return (f"{self.desc}: " if self.desc else "") + ", ".join(parts)

    def _write(self, now: float, final: bool = False) -> None:
        self._last_line = now
        try:
            self.file.write(self.line(now, final) + "\n")
            self.file.flush()
        except (ValueError, OSError):  # the stream went away; progress is not worth failing
            pass


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.1f}"


class TrackBar:
    """The ``track`` bar: answered frames of ``total``, rate in frames/s, branch,
    drops and whether semantic proposals are available."""

    def __init__(self, total: int | None, desc: str = "track", enabled: bool = True) -> None:
        self._bar = progress_bar(desc, total or None, "frame", enabled, dynamic_ncols=True,
                                 smoothing=0.1)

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
        write(message)

    def close(self) -> None:
        self._bar.close()


class JobBar:
    """The ``jobs wait`` bar: frames done of frames total, and the job's state."""

    def __init__(self, desc: str, enabled: bool = True) -> None:
        self._bar = progress_bar(desc, None, "frame", enabled, dynamic_ncols=True)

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
