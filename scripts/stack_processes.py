"""The processes of ``scripts/stack.py``: pid files that know their process (pid and
start time, checked against ``/proc``), and stopping a group of them. Used by
``make up``, ``make down`` and ``make status`` only."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ENGINE = "vlm-engine"
"""The optional process of ``BREATHVL_STACK_VLM=served`` (see scripts/stack.py)."""


def proc_start_time(pid: int) -> int | None:
    """The process's start time (clock ticks since boot), None when it is gone or a
    zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[19])


def proc_cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def command_matches(name: str, cmdline: list[str]) -> bool:
    """Whether ``cmdline`` is the process ``up`` started as ``name``."""
    if name == "redis":
        return bool(cmdline) and "redis-server" in cmdline[0]
    if name == ENGINE:
        return cmdline[1:6] == ["-m", "breathvl.cli", "vlm", "serve", "--host"]
    return f"services.{name}" in cmdline


@dataclass(frozen=True)
class PidFile:
    """``pids/<name>.pid``: the pid on the first line, its start time on the second."""

    name: str
    path: Path
    pid: int
    start_time: int | None

    @staticmethod
    def read(name: str, path: Path) -> PidFile | None:
        try:
            lines = path.read_text().split()
            return PidFile(name, path, int(lines[0]), int(lines[1]) if len(lines) > 1 else None)
        except (OSError, ValueError, IndexError):
            return None

    @staticmethod
    def write(name: str, path: Path, pid: int) -> PidFile:
        start = proc_start_time(pid)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{pid}\n{start if start is not None else ''}\n")
        return PidFile(name, path, pid, start)

    def owned(self) -> bool:
        """True while the pid is still the process ``up`` started."""
        start = proc_start_time(self.pid)
        if start is None:
            return False
        if self.start_time is not None and start != self.start_time:
            return False
        return command_matches(self.name, proc_cmdline(self.pid))


def signal_group(pid: int, sig: int) -> None:
    """Signal ``pid``'s process group when it leads one (``up`` starts each process
    in its own session), else the process alone."""
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
        else:
            os.kill(pid, sig)
    except ProcessLookupError:
        pass


def stop_processes(files: list[PidFile], grace: float, say: Callable[[str], None]) -> None:
    """SIGTERM the owned processes, SIGKILL what is left after ``grace`` s; remove
    every pid file."""
    owned = [f for f in files if f.owned()]
    for f in files:
        if f not in owned:
            say(f"{f.name}: not running (pid {f.pid} is gone or another program)")
    for f in owned:
        signal_group(f.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(f.owned() for f in owned):
        time.sleep(0.1)
    for f in owned:
        if f.owned():
            say(f"{f.name}: still running after {grace:.0f} s, killing (pid {f.pid})")
            signal_group(f.pid, signal.SIGKILL)
        else:
            say(f"{f.name}: stopped (pid {f.pid})")
        try:  # leftovers of the group (e.g. an RQ work horse)
            os.killpg(f.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    kill_deadline = time.monotonic() + 5
    while time.monotonic() < kill_deadline and any(f.owned() for f in owned):
        time.sleep(0.05)
    for f in files:
        f.path.unlink(missing_ok=True)
