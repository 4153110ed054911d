"""How many threads numpy's BLAS (OpenBLAS) uses in this process.

The tracker's linear algebra is small (3x3 rotations, a few hundred points, 64x64
depth maps), where a multi-threaded BLAS only adds cost: OpenBLAS's idle threads
spin on the cores that the renderer, perception and the other sessions need. On the
2-core development machine, one BLAS thread took the in-process ``navigator`` from
about 70 to about 48 CPU-ms per frame, with the same poses to the byte
(docs/load.md). So every entry point (the ``breathvl`` command, the services, the
benches) sets it once at start with :func:`limit_blas_threads`; code that imports
the library as a package keeps its own setting.
"""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits

from breathvl.errors import BreathVLError

BLAS_THREADS_ENV = "BREATHVL_BLAS_THREADS"
"""The environment variable that overrides :data:`DEFAULT_BLAS_THREADS`."""

DEFAULT_BLAS_THREADS = 1
"""BLAS threads per process; 0 keeps the BLAS library's own default (all cores)."""


class InvalidBlasThreads(BreathVLError):
    """A BLAS thread count that is not a whole number >= 0."""


def blas_threads_from_env(environ: dict[str, str] | None = None) -> int:
    """The BLAS thread count that ``BREATHVL_BLAS_THREADS`` asks for
    (:data:`DEFAULT_BLAS_THREADS` when unset or empty)."""
    raw = (os.environ if environ is None else environ).get(BLAS_THREADS_ENV, "").strip()
    if not raw:
        return DEFAULT_BLAS_THREADS
    try:
        threads = int(raw)
    except ValueError:
        threads = -1
    if threads < 0:
        raise InvalidBlasThreads(f"{BLAS_THREADS_ENV} must be a whole number >= 0 "
                                 f"(0 = the BLAS library's default), got {raw!r}")
    return threads


def limit_blas_threads(threads: int | None = None) -> int:
    """Set this process's BLAS thread count and return it.

    Args:
        threads: threads for every BLAS library loaded in the process (OpenBLAS,
            MKL); 0 leaves them as they are; None reads ``BREATHVL_BLAS_THREADS``.
    Raises:
        InvalidBlasThreads: a negative count, or an environment value that is not a
            whole number.
    """
    n = blas_threads_from_env() if threads is None else int(threads)
    if n < 0:
        raise InvalidBlasThreads(f"BLAS threads must be >= 0, got {n}")
    if n > 0:
        threadpool_limits(limits=n, user_api="blas")
    return n
