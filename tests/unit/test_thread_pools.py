"""Thread pools per process (breathvl.thread_pools): the environment's values, their
errors, and the limits as OpenBLAS and OpenCV report them in a fresh process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from breathvl.thread_pools import (
    BLAS_THREADS_ENV,
    DEFAULT_THREADS,
    OPENCV_THREADS_ENV,
    InvalidThreadCount,
    limit_thread_pools,
    threads_from_env,
)


def test_the_environment_gives_the_count_and_unset_gives_the_default() -> None:
    assert DEFAULT_THREADS == 1
    assert threads_from_env(BLAS_THREADS_ENV, {}) == 1
    assert threads_from_env(BLAS_THREADS_ENV, {BLAS_THREADS_ENV: " "}) == 1
    assert threads_from_env(BLAS_THREADS_ENV, {BLAS_THREADS_ENV: "3"}) == 3
    assert threads_from_env(OPENCV_THREADS_ENV, {OPENCV_THREADS_ENV: "0"}) == 0


@pytest.mark.parametrize("raw", ["-1", "two", "1.5"])
def test_a_bad_value_names_the_variable(raw: str) -> None:
    with pytest.raises(InvalidThreadCount, match=f"{OPENCV_THREADS_ENV}.*{raw!r}"):
        threads_from_env(OPENCV_THREADS_ENV, {OPENCV_THREADS_ENV: raw})
    with pytest.raises(InvalidThreadCount, match="BLAS threads must be >= 0"):
        limit_thread_pools(-2, 1)
    with pytest.raises(InvalidThreadCount, match="OpenCV threads must be >= 0"):
        limit_thread_pools(1, -1)


_PROBE = """
import json, sys
import cv2
from threadpoolctl import threadpool_info
from breathvl.thread_pools import limit_thread_pools
def blas():
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
before = (blas(), cv2.getNumThreads())
args = [None if a == "env" else int(a) for a in sys.argv[1:]]
got = limit_thread_pools(*args)
print(json.dumps({"got": got, "before": before, "after": (blas(), cv2.getNumThreads())}))
"""


def _probe(args: list[str], env: dict[str, str]) -> dict:
    clean = {k: v for k, v in os.environ.items()
             if k not in (BLAS_THREADS_ENV, OPENCV_THREADS_ENV, "OPENBLAS_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", _PROBE, *args], check=True, text=True,
                         capture_output=True, env={**clean, **env}).stdout
    return json.loads(out)


def test_the_limits_reach_numpys_blas_and_opencv_in_a_fresh_process() -> None:
    r = _probe(["env", "env"], {})  # unset: one thread each
    assert r["got"] == [1, 1] and r["after"][0] and set(r["after"][0]) == {1}
    assert r["after"][1] == 1
    r = _probe(["env", "env"], {BLAS_THREADS_ENV: "2", OPENCV_THREADS_ENV: "3"})
    assert r["got"] == [2, 3] and set(r["after"][0]) == {2} and r["after"][1] == 3
    r = _probe(["2", "2"], {BLAS_THREADS_ENV: "1"})  # the arguments win
    assert r["got"] == [2, 2] and set(r["after"][0]) == {2} and r["after"][1] == 2
    r = _probe(["0", "0"], {})  # 0 leaves the libraries' own counts as they were
    assert r["got"] == [0, 0] and r["after"] == r["before"]
