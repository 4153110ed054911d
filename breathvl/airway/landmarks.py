"""Landmark points of a map's branches (SPEC: "the lumen centre seen from inside the
parent, i.e. the farthest visible centerline point of that branch").

Viewpoint: for a branch with a parent, the parent's centerline point two parent
radii (the parent's radius at its distal end) before the parent's distal end, or
the parent's midpoint when that is closer to the parent's start (parents shorter
than four radii). For the root, its own first centerline point.

Each branch centerline is resampled at ``step`` mm (0.5 by default); the landmark is
the farthest sample (in arclength) such that it and every sample before it are
visible from the viewpoint (the segment crosses no wall, RayCaster.visible's
0.05 mm tolerance). When not even the first sample is visible, the landmark is the
branch's first point (its bifurcation). All rays go to Embree in one batch.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import Branch, CenterlineTree

FloatArray = NDArray[np.float64]
VISIBILITY_TOLERANCE = 0.05  # mm, as RayCaster.visible


def viewpoint(tree: CenterlineTree, name: str) -> FloatArray:
    """(3,) mm: where a branch's landmark is seen from (see module docstring)."""
    branch = tree[name]
    if branch.parent is None:
        return branch.points[0].copy()
    parent = tree[branch.parent]
    length = parent.length
    back = 2.0 * float(parent.radii[-1])
    s = max(length - back, 0.5 * length)
    return tree.point_at_depth(parent.name, s / max(length, 1e-12))


def densify(branch: Branch, step: float = 0.5) -> tuple[FloatArray, FloatArray]:
    """Samples of a branch centerline every ``step`` mm (both ends included):
    (M, 3) points, mm, and their (M,) arclength from the branch start, mm."""
    s = branch.arclength
    n = max(int(np.ceil(s[-1] / step)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    pts = np.stack([np.interp(t, s, branch.points[:, k]) for k in range(3)], axis=1)
    return pts, t


def compute_landmarks(amap: AirwayMap, step: float = 0.5) -> CenterlineTree:
    """A copy of ``amap.tree`` whose every branch carries its ``landmark`` (3,) mm."""
    tree = amap.tree
    samples = [densify(b, step)[0] for b in tree]
    views = [viewpoint(tree, b.name) for b in tree]
    targets = np.concatenate(samples)
    origins = np.concatenate([np.broadcast_to(v, s.shape) for v, s in zip(views, samples,
                                                                          strict=True)])
    ray = targets - origins
    length = np.linalg.norm(ray, axis=1)
    visible = np.ones(len(ray), dtype=bool)
    cast = length > 1e-9  # a target at the viewpoint itself is visible
    if cast.any():
        dist, _ = amap.raycaster.cast(origins[cast], ray[cast])
        visible[cast] = dist >= length[cast] - VISIBILITY_TOLERANCE
    out: dict[str, FloatArray | None] = {}
    start = 0
    for b, pts in zip(tree, samples, strict=True):
        vis = visible[start:start + len(pts)]
        start += len(pts)
        hidden = np.flatnonzero(~vis)
        last = (len(pts) - 1) if len(hidden) == 0 else int(hidden[0]) - 1
        out[b.name] = pts[max(last, 0)].copy()
    return tree.with_landmarks(out)
