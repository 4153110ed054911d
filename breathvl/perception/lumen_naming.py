"""Naming lumens after branches: a frame's lumens become landmarks (``source = "lumen"``).

The airway tree's branches are projected into the frame at the current pose estimate
(e.g. ``AirwayMap.visible_branches``) and each lumen
(:class:`~breathvl.perception.lumens.Lumen`) takes the name of the branch projected
nearest to it, one-to-one (the BronchoTrack idea); :func:`assign_branches` does it
frame by frame, without memory.

Pixels: frame pixels, origin at the top-left pixel's corner.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from breathvl.perception.base import LandmarkDetection, NamedPoint
from breathvl.perception.lumens import Lumen

Candidate = NamedPoint
"""A branch's landmark projected into the frame (e.g. ``VisibleLandmark``)."""


def age_factor(age: int) -> float:
    """Trust in a lumen track seen in ``age`` frames: 1 - 0.5**age (0.5 for a new one,
    0.875 after three frames, -> 1)."""
    return 1.0 - 0.5 ** max(int(age), 0)


def _distances(lumens: Sequence[Lumen], candidates: Sequence[Candidate]) -> NDArray[np.float64]:
    a = np.array([[lu.x, lu.y] for lu in lumens], dtype=np.float64).reshape(-1, 2)
    b = np.array([[c.x, c.y] for c in candidates], dtype=np.float64).reshape(-1, 2)
    out: NDArray[np.float64] = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return out


def _gate_sigma(image_size: tuple[int, int], max_distance_fraction: float,
                sigma_fraction: float | None) -> tuple[float, float]:
    w, h = image_size
    gate = max_distance_fraction * min(w, h)
    sigma = (sigma_fraction * min(w, h)) if sigma_fraction is not None else gate / 2.0
    return gate, max(sigma, 1e-9)


def _match(cost: NDArray[np.float64], allowed: NDArray[np.bool_]) -> list[tuple[int, int]]:
    if cost.size == 0 or not allowed.any():
        return []
    big = float(np.abs(cost[allowed]).max()) * 10.0 + 1e6
    c = np.where(allowed, cost, big)
    rows, cols = linear_sum_assignment(c)
    return [(int(r), int(k)) for r, k in zip(rows, cols, strict=True) if allowed[r, k]]


def assign_branches(lumens: Sequence[Lumen], candidates: Sequence[Candidate],
                    image_size: tuple[int, int], max_distance_fraction: float = 0.25,
                    sigma_fraction: float | None = None) -> list[LandmarkDetection]:
    """Name lumens after the candidate branches projected nearest to them, one-to-one.

    Args:
        lumens: this frame's lumens (frame pixels).
        candidates: objects with ``.name, .x, .y`` (frame pixels, corner origin),
            e.g. ``AirwayMap.visible_branches(pose, intrinsics)`` at the current pose
            estimate, usually restricted to the children of the current branch.
        image_size: (width, height) of the frame, px.
        max_distance_fraction: gate, as a fraction of min(width, height): a lumen
            farther than this from a candidate is never matched to it.
        sigma_fraction: σ of the match quality, fraction of min(width, height);
            None = half the gate.
    Returns:
        One detection per matched pair (Hungarian assignment on the pixel distance),
        at the lumen's position, ``source = "lumen"``, visibility
        ``exp(-d² / 2σ²) * age_factor(lumen.age)``.
    """
    if not lumens or not candidates:
        return []
    gate, sigma = _gate_sigma(image_size, max_distance_fraction, sigma_fraction)
    d = _distances(lumens, candidates)
    out = []
    for i, j in _match(d, d <= gate):
        lu, ca = lumens[i], candidates[j]
        q = math.exp(-d[i, j] ** 2 / (2.0 * sigma * sigma))
        out.append(LandmarkDetection(name=ca.name, x=lu.x, y=lu.y,
                                     visibility=q * age_factor(lu.age), source="lumen"))
    return out
