"""bench/load.py's CPU accounting: a process's CPU time from /proc, and the table cell."""

from __future__ import annotations

import math
import os
import sys
import time

import pytest

from tests.bench_scripts import bench_script


@pytest.fixture(scope="module")
def load():
    with bench_script("load") as module:
        yield module


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads Linux's /proc")
def test_a_processs_cpu_time_is_what_the_kernel_counted(load):
    before = load.process_cpu_s(os.getpid())
    t_end = time.process_time() + 0.3
    while time.process_time() < t_end:
        pass
    after = load.process_cpu_s(os.getpid())
    assert after - before == pytest.approx(0.3, abs=0.05)
    assert after == pytest.approx(sum(os.times()[:2]), abs=0.05)


def test_a_process_that_is_gone_has_no_cpu_time(load):
    assert math.isnan(load.process_cpu_s(2**31 - 1))


def test_the_cell_gives_the_total_the_cores_and_the_shares_largest_first(load):
    row = {"cpu_ms_per_pose": {"client": 1.25, "gateway": 16.6, "vlm": 9.1},
           "cpu_cores": 1.4237}
    assert load.cpu_cell(row) == "27.0 (1.42): gateway 16.6, vlm 9.1, client 1.2"
    assert load.cpu_cell({}) == "-"
