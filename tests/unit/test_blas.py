"""BLAS threads per process (breathvl.blas): the environment's value, its errors, and
the limit as OpenBLAS reports it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from breathvl.blas import (
    BLAS_THREADS_ENV,
    DEFAULT_BLAS_THREADS,
    InvalidBlasThreads,
    blas_threads_from_env,
    limit_blas_threads,
)


def test_the_environment_gives_the_count_and_unset_gives_the_default() -> None:
    assert DEFAULT_BLAS_THREADS == 1
    assert blas_threads_from_env({}) == 1
    assert blas_threads_from_env({BLAS_THREADS_ENV: " "}) == 1
    assert blas_threads_from_env({BLAS_THREADS_ENV: "3"}) == 3
    assert blas_threads_from_env({BLAS_THREADS_ENV: "0"}) == 0


@pytest.mark.parametrize("raw", ["-1", "two", "1.5"])
def test_a_bad_value_names_the_variable(raw: str) -> None:
    with pytest.raises(InvalidBlasThreads, match=f"{BLAS_THREADS_ENV}.*{raw!r}"):
        blas_threads_from_env({BLAS_THREADS_ENV: raw})
    with pytest.raises(InvalidBlasThreads, match="must be >= 0"):
        limit_blas_threads(-2)


_PROBE = """
import sys
from threadpoolctl import threadpool_info
import numpy
from breathvl.blas import limit_blas_threads
before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
n = limit_blas_threads(None if sys.argv[1] == "env" else int(sys.argv[1]))
after = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
print(n, before, after)
"""


def _probe(arg: str, env: dict[str, str]) -> tuple[int, list[int], list[int]]:
    import json
    import os

    out = subprocess.run([sys.executable, "-c", _PROBE, arg], check=True, text=True,
                         capture_output=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "", **env}).stdout.split(" ", 1)
    before, after = json.loads("[" + out[1].replace("] [", "],[") + "]")
    return int(out[0]), before, after


def test_the_limit_reaches_numpys_blas_in_a_fresh_process() -> None:
    n, before, after = _probe("env", {BLAS_THREADS_ENV: "1"})
    assert n == 1 and after and all(t == 1 for t in after), (before, after)
    n, before, after = _probe("2", {BLAS_THREADS_ENV: "1"})  # the argument wins
    assert n == 2 and all(t == 2 for t in after), (before, after)
    # 0 leaves the library's own count as it was
    n, before, after = _probe("0", {})
    assert n == 0 and after == before
