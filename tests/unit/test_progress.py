"""breathvl.progress: a tqdm bar on a terminal, a few plain lines elsewhere."""

from __future__ import annotations

import io

from tqdm import tqdm

from breathvl.progress import LineProgress, Progress, is_terminal, progress_bar, write


class FakeClock:
    """Seconds that advance by ``step`` on every call."""

    def __init__(self, step: float) -> None:
        self.t = 0.0
        self.step = step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_a_tqdm_bar() -> None:
    bar = progress_bar(range(3), desc="x", file=Terminal())
    assert isinstance(bar, tqdm)
    assert list(bar) == [0, 1, 2]


def test_a_disabled_bar_is_tqdm_and_writes_nothing() -> None:
    out = io.StringIO()
    bar = progress_bar(range(3), desc="x", disable=True, file=out)
    assert isinstance(bar, tqdm)
    assert list(bar) == [0, 1, 2]
    assert out.getvalue() == ""


def test_a_file_gets_line_progress_with_one_line_at_the_end() -> None:
    out = io.StringIO()
    bar = progress_bar(range(1000), desc="frames", unit="frame", file=out)
    assert isinstance(bar, LineProgress)
    assert sum(bar) == sum(range(1000))
    lines = out.getvalue().splitlines()
    # 1000 fast steps: no interval passed, so only the final line; no carriage return
    assert len(lines) == 1 and "\r" not in out.getvalue()
    assert lines[0].startswith("frames: 1000/1000 frame (100%), ")
    assert "(done)" in lines[0]


def test_lines_come_every_interval_not_every_update() -> None:
    out = io.StringIO()
    # every clock reading advances 1 s; one line per 10 s of updates
    bar: LineProgress[int] = LineProgress(desc="track", total=100, unit="frame", file=out, interval_s=10.0,
                       clock=FakeClock(1.0))
    for _ in range(100):
        bar.update(1)
    bar.close()
    bar.close()  # idempotent: no second final line
    lines = out.getvalue().splitlines()
    assert len(lines) == 10 + 1
    assert lines[0].startswith("track: 10/100 frame (10%), 1.0 frame/s, 10.0 s")
    assert lines[-1].startswith("track: 100/100 frame (100%), ")
    assert lines[-1].endswith("(done)")


def test_postfix_description_and_unknown_total_show_in_the_line() -> None:
    out = io.StringIO()
    # the clock reads 0.5 s at the start, 1.0 s at the update: 2 batches in 0.5 s
    bar: LineProgress[int] = LineProgress(total=None, unit="batch", file=out, interval_s=0.0,
                       clock=FakeClock(0.5))
    bar.set_description("depth 1/16")
    bar.set_postfix({"branch": "RMB"}, refresh=False, loss="0.1234")
    bar.update(2)
    assert out.getvalue() == "depth 1/16: 2 batch, 4.0 batch/s, 0.5 s, branch=RMB, loss=0.1234\n"
    bar.total = 4  # set later, as the client's job bar does
    assert bar.line(now=bar._start + 1.0).startswith("depth 1/16: 2/4 batch (50%)")


def test_leave_false_writes_no_final_line() -> None:
    out = io.StringIO()
    assert list(progress_bar(["a", "b"], desc="surface", leave=False, file=out)) == ["a", "b"]
    assert out.getvalue() == ""


def test_context_manager_closes_and_a_closed_stream_does_not_fail() -> None:
    out = io.StringIO()
    bar: Progress[int]
    with progress_bar(total=2, desc="eval", file=out) as bar:
        bar.update(2)
    assert out.getvalue().startswith("eval: 2/2 it (100%)")
    gone = io.StringIO()
    bar2: Progress[int] = progress_bar(total=1, file=gone)
    gone.close()
    assert not is_terminal(gone)
    bar2.update(1)
    bar2.close()


def test_write_goes_to_the_given_stream() -> None:
    out = io.StringIO()
    write("warning: vlm unavailable", file=out)
    assert out.getvalue() == "warning: vlm unavailable\n"
