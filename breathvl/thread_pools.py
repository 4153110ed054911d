"""How many threads the numerical libraries' own pools use in this process: numpy's
BLAS (OpenBLAS) and OpenCV.

The tracker's work per call is small (3x3 rotations, a few hundred points, 64x64
depth maps, 200x200 images), where a pool of one thread per core only adds cost:
the idle pool threads spin on the cores that the renderer, perception and the other
sessions need. On the 2-core development machine, ``breathvl track`` of 300 frames
with the ``navigator`` took 24 instead of 32 s of user CPU and ran at about 30
instead of 23 fps, with the same poses to the byte; through the stack, three live
15 fps sessions dropped 0-28 % of frames instead of 37-50 % (docs/load.md). A float32
product's last bits depend on the BLAS thread count, so one thread makes the results
independent of the machine's core count, and some cases' poses differ from those
with the default pools (``breath-vl`` on seed 201: docs/load.md). So every entry
point (the ``breathvl`` command, the services, the benches) sets them once at start
with :func:`limit_thread_pools`; code that imports the library as a package keeps
its own setting.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import cv2
from threadpoolctl import threadpool_limits

from breathvl.errors import BreathVLError

BLAS_THREADS_ENV = "BREATHVL_BLAS_THREADS"
OPENCV_THREADS_ENV = "BREATHVL_OPENCV_THREADS"

DEFAULT_THREADS = 1
"""Threads per pool and process; 0 keeps the library's own default (one per core)."""


class InvalidThreadCount(BreathVLError):
    """A thread count that is not a whole number >= 0."""


def threads_from_env(name: str, environ: Mapping[str, str] | None = None) -> int:
    """The thread count the environment variable ``name`` asks for
    (:data:`DEFAULT_THREADS` when unset or empty)."""
    raw = (os.environ if environ is None else environ).get(name, "").strip()
    if not raw:
        return DEFAULT_THREADS
    try:
        threads = int(raw)
    except ValueError:
        threads = -1
    if threads < 0:
        raise InvalidThreadCount(f"{name} must be a whole number >= 0 "
                                 f"(0 = the library's default), got {raw!r}")
    return threads


def limit_thread_pools(blas: int | None = None, opencv: int | None = None) -> tuple[int, int]:
    """Set this process's BLAS and OpenCV thread counts; return them.

    Args:
        blas: threads of every BLAS library loaded in the process (OpenBLAS, MKL);
            0 leaves them as they are; None reads ``BREATHVL_BLAS_THREADS``.
        opencv: threads of OpenCV's parallel loops (``cv2.setNumThreads``); 0
            leaves them as they are; None reads ``BREATHVL_OPENCV_THREADS``.
    Raises:
        InvalidThreadCount: a negative count, or an environment value that is not a
            whole number.
    """
    b = threads_from_env(BLAS_THREADS_ENV) if blas is None else int(blas)
    c = threads_from_env(OPENCV_THREADS_ENV) if opencv is None else int(opencv)
    for name, n in (("BLAS", b), ("OpenCV", c)):
        if n < 0:
            raise InvalidThreadCount(f"{name} threads must be >= 0, got {n}")
    if b > 0:
        threadpool_limits(limits=b, user_api="blas")
    if c > 0:
        cv2.setNumThreads(c)
    return b, c
