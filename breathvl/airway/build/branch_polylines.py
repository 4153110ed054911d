"""From the final branch graph to the centerline tree (steps 9 and 11 of
:mod:`~breathvl.airway.build.skeleton`): edges resampled and smoothed with their
ends pinned, radii held over bifurcation spheres and tip caps, branches named by
hierarchy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.ndimage import gaussian_filter1d

from breathvl.airway.build.skeleton_graph import FloatArray, SkeletonGraph
from breathvl.airway.tree import Branch, CenterlineTree


def _resample(pts: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, k]) for k in range(3)], axis=1), t


def _smooth_pinned(pts: FloatArray, sigma_samples: float) -> FloatArray:
    """Gaussian smoothing with both ends fixed (odd reflection about each end,
    which keeps straight lines straight)."""
    n = len(pts)
    if n < 3 or sigma_samples <= 0:
        return pts
    pad = min(n - 1, int(np.ceil(3 * sigma_samples)))
    head = 2 * pts[0] - pts[1:pad + 1][::-1]
    tail = 2 * pts[-1] - pts[-pad - 1:-1][::-1]
    ext = np.concatenate([head, pts, tail])
    sm = gaussian_filter1d(ext, sigma_samples, axis=0, mode="nearest")[pad:pad + n]
    sm[0], sm[-1] = pts[0], pts[-1]
    return sm


def smooth_edges(g: SkeletonGraph, step: float, sigma_mm: float) -> None:
    """Resample every edge every ``step`` mm and smooth it (ends pinned at the
    nodes), in place; ``dt`` follows by arclength."""
    for e in g.edges.values():
        seg = np.linalg.norm(np.diff(e.pts, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        rp, t = _resample(e.pts, step)
        e.dt = np.interp(t, s, e.dt)
        e.pts = _smooth_pinned(rp, sigma_mm / step)


def _hold_radii(radius: FloatArray, s: FloatArray, start_r: float | None, end_r: float,
                floor: float) -> FloatArray:
    """Radii along a branch with the bifurcation spheres and the tip cap held at
    the value just outside them, median-filtered (:mod:`.skeleton`, step 11)."""
    r = radius.copy()
    length = s[-1]
    ok = s <= length - end_r
    if start_r is not None:
        ok &= s >= start_r
    if ok.any():
        first, last = np.flatnonzero(ok)[[0, -1]]
        r[:first] = r[first]
        r[last + 1:] = r[last]
    else:
        r[:] = np.median(r)
    if len(r) >= 3:
        padded = np.concatenate([r[:1], r, r[-1:]])
        r = np.median(np.stack([padded[:-2], padded[1:-1], padded[2:]]), axis=0)
    return np.maximum(r, floor)


def emit_tree(g: SkeletonGraph, root: int, radius_at: Callable[[FloatArray], FloatArray],
              floor: float, orientation: str | None) -> CenterlineTree:
    """The CenterlineTree of a rooted graph whose edges are final polylines
    (``radius_at``: (N, 3) mm -> (N,) lumen radius, mm):
    branches in depth-first order, hierarchical names (:mod:`.skeleton`, step 11)."""
    children: dict[int, list[tuple[int, int]]] = {}  # node -> [(edge, child node)]
    order = [root]
    seen = {root}
    i = 0
    while i < len(order):
        n = order[i]
        i += 1
        for k in g.inc[n]:
            m = g.edges[k].other(n)
            if m in seen:
                continue
            seen.add(m)
            children.setdefault(n, []).append((k, m))
            order.append(m)
    leaves_below: dict[int, int] = {}
    for n in reversed(order):
        kids = children.get(n, [])
        leaves_below[n] = 1 if not kids else sum(leaves_below[m] for _, m in kids)

    def kids_sorted(n: int) -> list[tuple[int, int]]:
        return sorted(children.get(n, []),
                      key=lambda km: (-leaves_below[km[1]], -g.edges[km[0]].length))

    drafts: list[tuple[str, str | None, tuple[str, ...], int, FloatArray, int, int]] = []
    (k0,) = g.inc[root]
    stack: list[tuple[int, int, int, str, str | None, int]] = [
        (k0, root, g.edges[k0].other(root), "B", None, 0)]
    while stack:
        k, a, b, name, parent, depth = stack.pop()
        kids = kids_sorted(b)
        names = [f"{name}.{j + 1}" for j in range(len(kids))]
        pts, _ = g.edges[k].from_node(a)
        drafts.append((name, parent, tuple(names), depth, pts, a, b))
        for (kk, m), nm in reversed(list(zip(kids, names, strict=True))):
            stack.append((kk, b, m, nm, name, depth + 1))
    all_pts = np.concatenate([d[4] for d in drafts])
    all_r = radius_at(all_pts)
    branches: list[Branch] = []
    start = 0
    for name, parent, kid_names, depth, pts, a, b in drafts:
        rr = all_r[start:start + len(pts)]
        start += len(pts)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        start_r = g.dt[a] if g.degree(a) >= 3 else None
        end_r = g.dt[b] if g.degree(b) >= 3 else float(np.median(rr))
        radii = _hold_radii(rr, s, start_r, end_r, floor)
        branches.append(Branch(name, parent, kid_names, depth, pts, radii))
    return CenterlineTree(branches, orientation=orientation)
