"""Progress bars that suit where stderr goes: a tqdm bar on a terminal, a plain line
every few seconds (and one at the end) in a log file, a pipe or CI.

A tqdm bar redraws itself with carriage returns many times a second; written to a
file (``make demo > log``) that is thousands of updates on one line. ``progress_bar``
has tqdm's call shape for what the code base uses (wrapping an iterable, ``total``,
``update``, ``set_postfix``, ``set_description``, ``n``, ``total``, ``close``, use as a
context manager) and picks the kind of bar from ``file.isatty()``.

This is the base layer: it imports only the standard library and tqdm.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, Generic, Protocol, TextIO, TypeVar, overload

from tqdm import tqdm

T = TypeVar("T")

#: Seconds between two lines of a bar that is not on a terminal.
LINE_INTERVAL_S = 5.0


class Progress(Protocol[T]):
    """What a bar offers, whichever kind ``progress_bar`` returned."""

    n: float
    total: float | None

    def __iter__(self) -> Iterator[T]: ...

    def __enter__(self) -> Progress[T]: ...

    def __exit__(self, *exc: object) -> None: ...

    def update(self, n: float = 1) -> bool | None: ...

    def set_postfix(self, ordered_dict: Mapping[str, Any] | None = None,
                    refresh: bool = True, **kwargs: Any) -> None: ...

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None: ...

    def close(self) -> None: ...


def is_terminal(stream: object) -> bool:
    """Whether ``stream`` is an open terminal (False for files, pipes, closed streams
    and objects without ``isatty``)."""
    isatty = getattr(stream, "isatty", None)
    if isatty is None:
        return False
    try:
        return bool(isatty())
    except (ValueError, OSError):  # closed, or detached
        return False


@overload
def progress_bar(iterable: Iterable[T], *, desc: str | None = None,
                 total: float | None = None, unit: str = "it", disable: bool = False,
                 leave: bool = True, file: TextIO | None = None,
                 interval_s: float = LINE_INTERVAL_S, **tqdm_kwargs: Any) -> Progress[T]: ...


@overload
def progress_bar(iterable: None = None, *, desc: str | None = None,
                 total: float | None = None, unit: str = "it", disable: bool = False,
                 leave: bool = True, file: TextIO | None = None,
                 interval_s: float = LINE_INTERVAL_S, **tqdm_kwargs: Any) -> Progress[Any]: ...


def progress_bar(iterable: Iterable[T] | None = None, *, desc: str | None = None,
                 total: float | None = None, unit: str = "it", disable: bool = False,
                 leave: bool = True, file: TextIO | None = None,
                 interval_s: float = LINE_INTERVAL_S, **tqdm_kwargs: Any) -> Progress[T]:
    """A progress bar on ``file`` (default: ``sys.stderr``, looked up at call time).

    On a terminal (``file.isatty()``), or when ``disable`` is set, this is
    ``tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, leave=leave,
    file=file, **tqdm_kwargs)``. Otherwise it is a :class:`LineProgress`, which writes
    one line at most every ``interval_s`` seconds while it advances, and a last line
    when it closes if ``leave`` (as tqdm keeps its last state on screen only if
    ``leave``); ``tqdm_kwargs`` (display options such as ``dynamic_ncols``) are then
    ignored. As with tqdm, ``total`` defaults to ``len(iterable)`` where it has one.
    """
    stream = sys.stderr if file is None else file
    if disable or is_terminal(stream):
        bar: Progress[T] = tqdm(iterable, desc=desc, total=total, unit=unit,
                                disable=disable, leave=leave, file=stream, **tqdm_kwargs)
        return bar
    return LineProgress(iterable, desc=desc, total=total, unit=unit, leave=leave,
                        file=stream, interval_s=interval_s)


def write(message: str, file: TextIO | None = None) -> None:
    """Write ``message`` and a newline to ``file`` (default ``sys.stderr``) without
    breaking a tqdm bar on the same terminal (``tqdm.write``)."""
    tqdm.write(message, file=sys.stderr if file is None else file)


class LineProgress(Generic[T]):
    """A progress bar for a stream that is not a terminal: plain lines such as
    ``track fam: 120/300 frame (40%), 24.1 frame/s, 5.0 s, branch=RMB``.

    ``n`` and ``total`` are public, as on tqdm (``total`` may be set later). A line
    is written by ``update`` (or iteration) when at least ``interval_s`` seconds
    passed since the bar started or since the last line; ``close`` writes the last
    line (if ``leave``) and is idempotent. ``clock`` (seconds, monotonic) is for tests.
    """

    def __init__(self, iterable: Iterable[T] | None = None, *, desc: str | None = None,
                 total: float | None = None, unit: str = "it", leave: bool = True,
                 file: TextIO | None = None, interval_s: float = LINE_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except (TypeError, AttributeError):
                total = None
        self.iterable = iterable
        self.desc = desc or ""
        self.total = total
        self.unit = unit
        self.leave = leave
        self.file = sys.stderr if file is None else file
        self.interval_s = interval_s
        self.n: float = 0
        self.postfix = ""
        self._clock = clock
        self._start = clock()
        self._last_line = self._start
        self._closed = False

    def __iter__(self) -> Iterator[T]:
        if self.iterable is None:
            raise TypeError("this progress bar wraps no iterable; call update() instead")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.total) if self.total is not None else 0

    def update(self, n: float = 1) -> bool | None:
        """Advance by ``n``; write a line if ``interval_s`` passed since the last."""
        self.n += n
        now = self._clock()
        if not self._closed and now - self._last_line >= self.interval_s:
            self._write(now)
            return True
        return None

    def set_postfix(self, ordered_dict: Mapping[str, Any] | None = None,
                    refresh: bool = True, **kwargs: Any) -> None:
        """Show ``key=value`` pairs after the counts on the next line (``refresh``
        is accepted for tqdm's sake; lines come on their own schedule)."""
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        """Replace the text before the counts."""
        self.desc = desc or ""

    def close(self) -> None:
        """Write the last line (if ``leave``); later calls do nothing."""
        if self._closed:
            return
        self._closed = True
        if self.leave:
            self._write(self._clock(), final=True)

    def line(self, now: float | None = None, final: bool = False) -> str:
        """The text of a line at time ``now`` (default: the clock's now)."""
        elapsed = (self._clock() if now is None else now) - self._start
        count = f"{_num(self.n)}"
        if self.total:
            count += f"/{_num(self.total)} {self.unit} ({100.0 * self.n / self.total:.0f}%)"
        else:
            count += f" {self.unit}"
        rate = f"{self.n / elapsed:.1f} {self.unit}/s" if elapsed > 0 else f"- {self.unit}/s"
        parts = [count, rate, f"{elapsed:.1f} s" + (" (done)" if final else "")]
        if self.postfix:
            parts.append(self.postfix)
        head = f"{self.desc}: " if self.desc else ""
        return head + ", ".join(parts)

    def _write(self, now: float, final: bool = False) -> None:
        self._last_line = now
        try:
            self.file.write(self.line(now, final) + "\n")
            self.file.flush()
        except (ValueError, OSError):  # the stream went away; progress is not worth failing
            pass


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.1f}"
