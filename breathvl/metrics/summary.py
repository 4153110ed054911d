"""Summaries of a list of values (latencies, stage timings): percentiles, mean, max.

One function, :func:`summarize_values`, for the bench, the perception and semantic
evaluations, ``breathvl track``'s ``track.json`` and the client's ``track.json``.
Percentiles are numpy's default (``method="linear"``) over the values as float64;
nothing is rounded. Only numpy is imported, so the client may use it cheaply.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import overload

import numpy as np
from numpy.typing import NDArray

P50_P95: tuple[str, ...] = ("p50", "p95")
"""The default statistics: the median and the 95th percentile."""


def _is_percentile(key: str) -> bool:
    return key.startswith("p") and key[1:].isdigit() and int(key[1:]) <= 100


def _stat(a: NDArray[np.float64], key: str) -> float:
    if key == "mean":
        return float(a.mean())
    if key == "max":
        return float(a.max())
    return float(np.percentile(a, int(key[1:])))


@overload
def summarize_values(values: Sequence[float], stats: Sequence[str] = ..., *,
                     empty: None = None, finite_only: bool = ...) -> dict[str, float | None]: ...


@overload
def summarize_values(values: Sequence[float], stats: Sequence[str] = ..., *,
                     empty: float, finite_only: bool = ...) -> dict[str, float]: ...


def summarize_values(values: Sequence[float], stats: Sequence[str] = P50_P95, *,
                     empty: float | None = None,
                     finite_only: bool = False) -> dict[str, float] | dict[str, float | None]:
    """The statistics ``stats`` of ``values``, in the order given.

    Args:
        values: the values (any unit; e.g. ms).
        stats: names among ``pNN`` (the NN-th percentile, numpy's linear method),
            ``mean`` and ``max``.
        empty: the value of every statistic when there is no value to summarize
            (None, or e.g. nan).
        finite_only: leave out the values that are not finite first.
    Returns:
        ``{stat: float}``, or ``{stat: empty}`` when no value is left.
    Raises:
        ValueError: an unknown statistic name.
    """
    bad = [k for k in stats if k not in ("mean", "max") and not _is_percentile(k)]
    if bad:
        raise ValueError(f"unknown statistic(s) {bad}: use 'pNN' (0-100), 'mean' or 'max'")
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if finite_only:
        a = a[np.isfinite(a)]
    if a.size == 0:
        return {key: empty for key in stats}
    return {key: _stat(a, key) for key in stats}
