"""The branch graph of an airway skeleton (step 2 of
:mod:`~breathvl.airway.build.skeleton`): skeleton voxels with one neighbour are end
nodes, 26-connected clusters of voxels with three or more neighbours are junction
nodes, the chains of two-neighbour voxels between them are edges. The graph is a
mutable multigraph that the later steps edit in place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse.csgraph import connected_components

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class SkeletonEdge:
    u: int
    v: int
    pts: FloatArray  # (k, 3) world mm, from node u to node v, both node positions included
    dt: FloatArray   # (k,) mm

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.pts, axis=0), axis=1).sum())

    def other(self, n: int) -> int:
        return self.v if n == self.u else self.u

    def from_node(self, n: int) -> tuple[FloatArray, FloatArray]:
        """Points and dt ordered away from node ``n``."""
        return (self.pts, self.dt) if n == self.u else (self.pts[::-1], self.dt[::-1])


class SkeletonGraph:
    """A mutable multigraph of skeleton nodes and chain edges."""

    def __init__(self, pos: FloatArray, dt: FloatArray) -> None:
        self.pos = {i: p for i, p in enumerate(pos)}
        self.dt = {i: float(d) for i, d in enumerate(dt)}
        self.edges: dict[int, SkeletonEdge] = {}
        self.inc: dict[int, set[int]] = {i: set() for i in range(len(pos))}
        self.cut_ends: set[int] = set()  # end nodes made by cutting a loop
        self._next = 0

    def add_node(self, pos: FloatArray, dt: float) -> int:
        n = max(self.inc) + 1 if self.inc else 0
        self.pos[n], self.dt[n], self.inc[n] = np.asarray(pos, dtype=np.float64), dt, set()
        return n

    def add(self, e: SkeletonEdge) -> int:
        k = self._next
        self._next += 1
        self.edges[k] = e
        self.inc[e.u].add(k)
        self.inc[e.v].add(k)
        return k

    def remove(self, k: int) -> None:
        e = self.edges.pop(k)
        self.inc[e.u].discard(k)
        self.inc[e.v].discard(k)

    def degree(self, n: int) -> int:
        return len(self.inc[n])

    def drop_isolated(self) -> None:
        for n in [n for n, ks in self.inc.items() if not ks]:
            del self.inc[n], self.pos[n], self.dt[n]

    def dissolve(self, n: int) -> None:
        """Join the two edges of a degree-2 node into one."""
        k1, k2 = sorted(self.inc[n])
        e1, e2 = self.edges[k1], self.edges[k2]
        if e1.other(n) == n or e2.other(n) == n:
            return
        p1, d1 = e1.from_node(n)
        p2, d2 = e2.from_node(n)
        a, b = e1.other(n), e2.other(n)
        pts = np.concatenate([p1[::-1], p2[1:]])
        dts = np.concatenate([d1[::-1], d2[1:]])
        self.remove(k1)
        self.remove(k2)
        self.add(SkeletonEdge(a, b, pts, dts))
        del self.inc[n], self.pos[n], self.dt[n]

    def dissolve_all(self) -> None:
        for n in [n for n in list(self.inc) if self.degree(n) == 2]:
            if n in self.inc and self.degree(n) == 2:
                self.dissolve(n)

    def contract(self, k: int) -> None:
        """Merge the two ends of edge ``k`` into one node at their mean position."""
        e = self.edges[k]
        a, b = e.u, e.v
        self.remove(k)
        new_pos = 0.5 * (self.pos[a] + self.pos[b])
        for kk in list(self.inc[b]):
            eb = self.edges[kk]
            pts = eb.pts.copy()
            if eb.u == b:
                eb.u = a
                pts[0] = new_pos
            if eb.v == b:
                eb.v = a
                pts[-1] = new_pos
            eb.pts = pts
            self.inc[a].add(kk)
        for kk in self.inc[a]:
            ea = self.edges[kk]
            if ea.u == a:
                ea.pts[0] = new_pos
            if ea.v == a:
                ea.pts[-1] = new_pos
        self.pos[a] = new_pos
        self.dt[a] = max(self.dt[a], self.dt[b])
        del self.inc[b], self.pos[b], self.dt[b]
        for kk in [kk for kk in self.inc[a] if self.edges[kk].u == self.edges[kk].v]:
            self.remove(kk)  # a second edge between the two: now a loop


_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) != (0, 0, 0)], dtype=np.int64)


def skeleton_adjacency(skel_ijk: IntArray, shape: tuple[int, ...]) -> sparse.csr_matrix:
    """Symmetric 26-adjacency of the skeleton voxels (boolean CSR)."""
    lin = np.asarray(np.ravel_multi_index(tuple(skel_ijk.T), shape), dtype=np.int64)
    order = np.argsort(lin)
    lin_sorted = lin[order]
    rows, cols = [], []
    for off in _OFFSETS:
        nb = skel_ijk + off
        ok = np.all((nb >= 0) & (nb < np.asarray(shape)), axis=1)
        nl = np.asarray(np.ravel_multi_index(tuple(nb[ok].T), shape), dtype=np.int64)
        pos = np.clip(np.searchsorted(lin_sorted, nl), 0, len(lin_sorted) - 1)
        hit = lin_sorted[pos] == nl
        src = np.flatnonzero(ok)[hit]
        rows.append(src)
        cols.append(order[pos[hit]])
    r, c = np.concatenate(rows), np.concatenate(cols)
    n = len(skel_ijk)
    return sparse.csr_matrix((np.ones(len(r), dtype=bool), (r, c)), shape=(n, n))


def build_graph(world: FloatArray, dt: FloatArray, adj: sparse.csr_matrix) -> SkeletonGraph:
    """Nodes (ends and junction clusters) and chain edges of a skeleton component."""
    deg = np.diff(adj.indptr)
    junction = deg >= 3
    node_of = np.full(len(world), -1, dtype=np.int64)
    # cluster adjacent junction voxels
    jidx = np.flatnonzero(junction)
    sub = adj[jidx][:, jidx]
    _, jlab = connected_components(sub, directed=False)
    n_junction = int(jlab.max()) + 1 if len(jidx) else 0
    node_of[jidx] = jlab
    ends = np.flatnonzero(deg == 1)
    node_of[ends] = n_junction + np.arange(len(ends))
    n_nodes = n_junction + len(ends)
    pos = np.zeros((n_nodes, 3))
    ndt = np.zeros(n_nodes)
    if len(jidx):
        counts = np.bincount(jlab, minlength=n_junction)
        for k in range(3):
            pos[:n_junction, k] = np.bincount(jlab, weights=world[jidx, k],
                                              minlength=n_junction) / counts
        np.maximum.at(ndt, jlab, dt[jidx])
    pos[n_junction:] = world[ends]
    ndt[n_junction:] = dt[ends]
    g = SkeletonGraph(pos, ndt)
    indptr, indices = adj.indptr, adj.indices
    visited = np.zeros(len(world), dtype=bool)
    seen_pairs: set[tuple[int, int]] = set()
    for p in np.flatnonzero(node_of >= 0):
        a = int(node_of[p])
        for q in indices[indptr[p]:indptr[p + 1]]:
            if node_of[q] >= 0:
                b = int(node_of[q])
                pair = (min(p, q), max(p, q))
                if b != a and pair not in seen_pairs:
                    seen_pairs.add(pair)
                    g.add(SkeletonEdge(a, b, np.stack([pos[a], pos[b]]),
                                np.array([ndt[a], ndt[b]])))
                continue
            if visited[q]:
                continue
            chain = [int(q)]
            visited[q] = True
            prev, cur = int(p), int(q)
            while True:
                nbrs = indices[indptr[cur]:indptr[cur + 1]]
                nxt = [int(x) for x in nbrs if x != prev and x != cur]
                if not nxt:
                    break
                nx_ = nxt[0]
                if node_of[nx_] >= 0 or visited[nx_]:
                    cur = nx_
                    break
                visited[nx_] = True
                chain.append(nx_)
                prev, cur = cur, nx_
            b = int(node_of[cur]) if node_of[cur] >= 0 else -1
            if b < 0:  # ran into a chain already walked (a loop with no node)
                continue
            idx = np.asarray(chain)
            g.add(SkeletonEdge(a, b, np.concatenate([pos[a:a + 1], world[idx], pos[b:b + 1]]),
                        np.concatenate([[ndt[a]], dt[idx], [ndt[b]]])))
    g.drop_isolated()
    return g
