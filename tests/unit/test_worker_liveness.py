"""When a worker registered in Redis counts as alive (services/common/healthcheck.py):
the rule behind job recovery and the ``jobs`` field of ``/readyz``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from datetime import UTC, datetime
from types import SimpleNamespace

from services.common.healthcheck import worker_is_alive

HOST = "this-host"


def registered(pid: int | None, birth: float, host: str = HOST) -> SimpleNamespace:
    return SimpleNamespace(hostname=host, pid=pid,
                           birth_date=datetime.fromtimestamp(birth, tz=UTC))


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_worker_of_this_host_whose_process_runs_is_alive() -> None:
    assert worker_is_alive(registered(os.getpid(), time.time()), HOST)


def test_a_worker_of_this_host_whose_process_is_gone_is_dead() -> None:
    assert not worker_is_alive(registered(dead_pid(), time.time()), HOST)
    assert not worker_is_alive(registered(None, time.time()), HOST)


def test_a_reused_pid_does_not_keep_a_dead_worker_alive() -> None:
    """A worker registered an hour ago with the pid this (newer) process now has: in a
    restarted container the new worker often gets the dead one's pid."""
    assert not worker_is_alive(registered(os.getpid(), time.time() - 3600), HOST)


def test_a_worker_of_another_host_is_alive_while_its_registration_lasts() -> None:
    assert worker_is_alive(registered(dead_pid(), time.time() - 3600, host="elsewhere"), HOST)
