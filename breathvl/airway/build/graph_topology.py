"""Edits of the branch graph's topology (steps 3, 5, 6 and 7 of
:mod:`~breathvl.airway.build.skeleton`): loops cut at their narrowest edge, spurs
pruned, the root chosen, close bifurcations merged into one.
"""

from __future__ import annotations

import numpy as np

from breathvl.airway.build.skeleton_graph import SkeletonEdge, SkeletonGraph
from breathvl.errors import InvalidAirwayMap


def cut_loops(g: SkeletonGraph) -> int:
    """Make the graph a tree: the maximum spanning tree with each edge weighted by
    its neck (its smallest interior radius), so each loop is broken at its
    narrowest edge, and that edge is cut at its narrowest point into two leaf
    edges (removed whole when it has fewer than four points). Returns the number
    of edges cut."""
    parent: dict[int, int] = {n: n for n in g.inc}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def neck(k: int) -> float:
        d = g.edges[k].dt
        return float((d[1:-1] if len(d) > 2 else d).min())

    order = sorted(g.edges, key=lambda k: -neck(k))
    cut = 0
    for k in order:
        e = g.edges[k]
        ru, rv = find(e.u), find(e.v)
        if ru != rv:
            parent[ru] = rv
            continue
        g.remove(k)
        cut += 1
        if e.u == e.v or len(e.pts) < 4:
            continue
        i = int(np.argmin(e.dt[1:-2])) + 1  # cut between points i and i + 1
        na = g.add_node(e.pts[i], float(e.dt[i]))
        nb = g.add_node(e.pts[i + 1], float(e.dt[i + 1]))
        g.cut_ends |= {na, nb}
        g.add(SkeletonEdge(e.u, na, e.pts[:i + 1], e.dt[:i + 1]))
        g.add(SkeletonEdge(nb, e.v, e.pts[i + 1:], e.dt[i + 1:]))
    g.dissolve_all()
    g.drop_isolated()
    return cut


def prune_spurs(g: SkeletonGraph, factor: float, keep: frozenset[int] = frozenset()) -> int:
    """Remove leaf edges shorter than ``factor`` times their junction's radius
    (:mod:`.skeleton`, step 5), never the edge of an end node in ``keep``."""
    pruned = 0
    while len(g.edges) > 1:
        by_junction: dict[int, list[int]] = {}
        for k, e in g.edges.items():
            du, dv = g.degree(e.u), g.degree(e.v)
            if (du == 1) == (dv == 1):
                continue
            j = e.v if du == 1 else e.u
            if e.other(j) in keep:
                continue
            if e.length < factor * g.dt[j]:
                by_junction.setdefault(j, []).append(k)
        if not by_junction:
            break
        for j, ks in by_junction.items():
            if len(ks) >= g.degree(j):  # every edge here is a spur: keep the longest
                ks = sorted(ks, key=lambda k: g.edges[k].length)[:-1]
            for k in ks:
                end = g.edges[k].other(j)
                g.remove(k)
                pruned += 1
                if g.degree(end) == 0:
                    del g.inc[end], g.pos[end], g.dt[end]
        g.dissolve_all()
        g.drop_isolated()
    return pruned


def choose_root(g: SkeletonGraph, orientation: str | None, ratio: float) -> tuple[int, str]:
    """The end node at the trachea's upper end (:mod:`.skeleton`, step 6)."""
    ends = [n for n in g.inc if g.degree(n) == 1]
    if not ends:
        raise InvalidAirwayMap("the airway skeleton has no end point (a closed loop?): "
                               "no tree-like component")
    bulk = {}
    for n in ends:
        (k,) = g.inc[n]
        e = g.edges[k]
        bulk[n] = e.length * float(np.median(e.dt)) ** 2
    best = max(bulk.values())
    if orientation in ("RAS", "LPS"):
        cands = [n for n in ends if bulk[n] >= ratio * best]
        root = max(cands, key=lambda n: float(g.pos[n][2]))
        rule = (f"most superior (+z, {orientation}) end node whose end branch's bulk "
                f"(length x radius^2) is at least {ratio:g} of the largest")
    else:
        root = max(ends, key=lambda n: bulk[n])
        rule = "end node of the bulkiest end branch (length x radius^2; orientation unknown)"
    return root, rule


def merge_close(g: SkeletonGraph, factor: float) -> int:
    """Contract internal edges shorter than ``factor`` times the larger ``dt`` of
    their junctions, shortest first (:mod:`.skeleton`, step 7). Returns the number
    contracted."""
    merged = 0
    while True:
        best, best_len = None, np.inf
        for k, e in g.edges.items():
            if e.u == e.v or g.degree(e.u) < 3 or g.degree(e.v) < 3:
                continue
            r = max(g.dt[e.u], g.dt[e.v])
            if e.length < factor * r and e.length < best_len:
                best, best_len = k, e.length
        if best is None:
            return merged
        g.contract(best)
        merged += 1
