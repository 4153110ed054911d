"""Moves of the branch graph's points (steps 4, 8 and 10 of
:mod:`~breathvl.airway.build.skeleton`): tips extended to the centre of the lumen's
end cap, bifurcations moved to where the branch axes meet, tips clipped back into
the surface.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.build.skeleton_graph import FloatArray, SkeletonGraph
from breathvl.airway.build.volume import AirwayVolume

MOVE_LIMIT = 2.0  # a junction moves by less than this times its radius


def extend_tips(g: SkeletonGraph, vol: AirwayVolume) -> int:
    """Extend each end node to where the lumen's end cap is centred: 3-D thinning
    erodes a tube's end by up to a radius. From the tip, along the direction of
    its last two radii of edge (or all of it when shorter), the lumen runs on
    for ``L``; the tip moves forward
    by ``L - dt`` (its own distance to the wall), the centre of a rounded end.
    The ends made by cutting a loop stay where they are (the lumen runs on there).
    Returns the number of tips moved by more than half a voxel."""
    step = 0.5 * float(vol.spacing.min())
    moved = 0
    for n in [n for n in g.inc if g.degree(n) == 1 and n not in g.cut_ends]:
        (k,) = g.inc[n]
        e = g.edges[k]
        pts, dt = e.from_node(n)  # pts[0] is the tip
        r_tip = g.dt[n]
        back = np.linalg.norm(pts - pts[0], axis=1)
        far = np.flatnonzero(back >= max(2.0 * r_tip, 2.0 * step))
        j = int(far[0]) if len(far) else int(np.argmax(back))
        if back[j] < 2.0 * step:
            continue
        u = pts[0] - pts[j]
        u /= np.linalg.norm(u)
        t = np.arange(1, int(np.ceil(4.0 * r_tip / step)) + 2) * step
        inside = vol.contains(pts[0] + t[:, None] * u)
        out = np.flatnonzero(~inside)
        run = t[out[0]] - step if len(out) else t[-1]
        ext = run - r_tip
        if ext <= step:
            continue
        n_new = max(int(np.ceil(ext / step)), 1)
        new = pts[0] + np.linspace(ext, 0.0, n_new, endpoint=False)[:, None] * u
        new_pts = np.concatenate([new, pts])
        new_dt = np.concatenate([np.full(n_new, r_tip), dt])
        e.pts, e.dt = (new_pts, new_dt) if e.u == n else (new_pts[::-1], new_dt[::-1])
        g.pos[n] = new[0]
        moved += 1
    return moved


def clip_tips(g: SkeletonGraph, inside: Callable[[FloatArray], NDArray[np.bool_]],
              root: int) -> int:
    """Cut end branches back into the surface that ``inside`` tests: a smoothed
    surface rounds thin branches' ends and closes where the lumen is under a voxel
    wide, and the centerline must stay in the lumen. A leaf edge ends at its last
    point before the first one outside (ignoring points within the junction's
    radius, where the straight run into the bifurcation may graze the wall); the
    root edge starts at its first point inside, counted from its end. An edge with
    fewer than two points left is removed. Returns the number of edges cut."""
    ends = [n for n in g.inc if g.degree(n) == 1]
    if not ends:
        return 0
    edges = [next(iter(g.inc[n])) for n in ends]
    flags = inside(np.concatenate([g.edges[k].pts for k in edges]))
    cut = 0
    start = 0
    for n, k in zip(ends, edges, strict=True):
        e = g.edges[k]
        ok = flags[start:start + len(e.pts)]
        start += len(e.pts)
        j = e.other(n)
        pts, dt = e.from_node(j)  # from the junction to the tip
        ok = ok if e.u == j else ok[::-1]
        if n == root:
            good = np.flatnonzero(ok)
            stop = int(good[-1]) + 1 if len(good) else 0
        else:
            near = np.linalg.norm(pts - g.pos[j], axis=1) < g.dt[j]
            bad = np.flatnonzero(~ok & ~near)
            stop = int(bad[0]) if len(bad) else len(pts)
        if stop == len(pts):
            continue
        cut += 1
        if stop < 2:
            g.remove(k)
            del g.inc[n], g.pos[n], g.dt[n]
            continue
        pts, dt = pts[:stop], dt[:stop]
        e.pts, e.dt = (pts, dt) if e.u == j else (pts[::-1], dt[::-1])
        g.pos[n] = pts[-1]
    g.dissolve_all()
    g.drop_isolated()
    return cut


def _axis_line(pts: FloatArray, center: FloatArray, r_near: float, r_far: float
               ) -> tuple[FloatArray, FloatArray] | None:
    """A point and unit direction of the straight axis of an edge just outside the
    junction at ``center``: its points between ``r_near`` and ``3 r_near`` from the
    junction and at least half ``r_far`` from its other end; None when fewer than
    three points are there or they span less than half ``r_near``."""
    d = np.linalg.norm(pts - center, axis=1)
    d_far = np.linalg.norm(pts - pts[-1], axis=1)
    sel = (d >= r_near) & (d <= 3.0 * r_near) & (d_far >= 0.5 * r_far)
    if sel.sum() < 3:
        return None
    q = pts[sel]
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c, full_matrices=False)
    u = vt[0]
    if np.ptp((q - c) @ u) < 0.5 * r_near:
        return None
    return c, u


def _axes_meet(g: SkeletonGraph, n: int, center: FloatArray) -> FloatArray | None:
    """The least-squares meeting point of the axes of node ``n``'s edges, fit
    around ``center`` (see :func:`refine_bifurcations`), or None."""
    r = g.dt[n]
    a_sum = np.zeros((3, 3))
    b_sum = np.zeros(3)
    lines = 0
    for k in g.inc[n]:
        e = g.edges[k]
        pts, _ = e.from_node(n)
        far = e.other(n)
        fit = _axis_line(pts, center, r, g.dt[far] if g.degree(far) >= 3 else 0.0)
        if fit is None:
            continue
        c, u = fit
        w = float(np.median(e.dt)) ** 2
        proj = np.eye(3) - np.outer(u, u)
        a_sum += w * proj
        b_sum += w * proj @ c
        lines += 1
    if lines < max(3, g.degree(n) - 1) or np.linalg.cond(a_sum) > 1e6:
        return None
    return np.asarray(np.linalg.solve(a_sum, b_sum), dtype=np.float64)


def refine_bifurcations(g: SkeletonGraph, vol: AirwayVolume) -> int:
    """Move each junction to the least-squares meeting point of the straight axes
    of its edges (each fit between one and three junction radii from the skeleton
    junction, weighted by its radius squared), where the branch axes really meet:
    the skeleton's junction lies distal to it by up to two radii. Only when the
    axes of at least three edges, and of all but at most one, could be fit, and
    only by less than ``MOVE_LIMIT`` times the junction's radius, to a point in
    the lumen. The edges lose their points inside the junction's sphere and run
    straight into the new point. Returns the number of junctions moved. (Refitting
    around the moved point was tried: it did not bring the points closer to the
    phantoms' true bifurcations.)"""
    moves: dict[int, FloatArray] = {}
    for n in g.inc:
        if g.degree(n) < 3:
            continue
        x = _axes_meet(g, n, g.pos[n])
        if (x is not None and np.linalg.norm(x - g.pos[n]) < MOVE_LIMIT * g.dt[n]
                and vol.contains(x)[0]):
            moves[n] = x
    for e in g.edges.values():
        for end, first in ((e.u, True), (e.v, False)):
            if end not in moves:
                continue
            old = g.pos[end]
            pts, dt = (e.pts, e.dt) if first else (e.pts[::-1], e.dt[::-1])
            inner = np.arange(1, len(pts) - 1)
            keep = inner[np.linalg.norm(pts[inner] - old, axis=1) >= g.dt[end]]
            new_p = np.concatenate([moves[end][None], pts[keep], pts[-1:]])
            new_d = np.concatenate([dt[:1], dt[keep], dt[-1:]])
            e.pts, e.dt = (new_p, new_d) if first else (new_p[::-1], new_d[::-1])
    for n, x in moves.items():
        g.pos[n] = x
    # an edge end that was moved at its other end too keeps its exact node points
    for e in g.edges.values():
        e.pts = e.pts.copy()
        e.pts[0], e.pts[-1] = g.pos[e.u], g.pos[e.v]
    return len(moves)
