"""The centerline tree of an airway: named branches, their polylines and radii.

Every branch starts at its parent's bifurcation (the parent's last point) and runs
distally. Coordinates are CT millimetres; radii are millimetres, one per point.
All queries are vectorized over points.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from breathvl.errors import InvalidAirwayMap, UnknownBranch
from breathvl.geometry import einsum_sum3

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


# above this many segments (a CT map's tree; a phantom's has 600-700), closest()
# searches only those near the points: 4x faster at 5,000, even at 700
_PREFILTER_SEGMENTS = 2000


@dataclass(frozen=True)
class Branch:
    """One airway branch.

    Attributes:
        name: unique anatomical or hierarchical name (``RB1``, ``RB1.a``).
        parent: the parent's name; ``None`` for the root (the trachea).
        children: names of the child branches, in order.
        generation: 0 for the trachea, 1 for the main bronchi, and so on.
        points: (N, 3) float64, mm, CT frame, N >= 2, from the start at the parent's
            bifurcation to the distal end.
        radii: (N,) float64, mm, lumen radius at each point.
        landmark: (3,) float64, mm, the lumen centre a detector reports for this
            branch (its farthest centerline point visible from inside the parent),
            or ``None`` until computed.
    """

    name: str
    parent: str | None
    children: tuple[str, ...]
    generation: int
    points: FloatArray
    radii: FloatArray
    landmark: FloatArray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", np.asarray(self.points, dtype=np.float64))
        object.__setattr__(self, "radii", np.asarray(self.radii, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "children", tuple(self.children))
        if self.landmark is not None:
            object.__setattr__(self, "landmark",
                               np.asarray(self.landmark, dtype=np.float64).reshape(3))

    @property
    def arclength(self) -> FloatArray:
        """(N,) cumulative arclength of the points from the branch start, mm."""
        return np.concatenate([[0.0], np.cumsum(self._segment_lengths)])

    @cached_property
    def length(self) -> float:
        """Total centerline length, mm (computed once: the tracker asks per frame)."""
        return float(self._segment_lengths.sum())

    @cached_property
    def _segment_lengths(self) -> FloatArray:
        """(N-1,) lengths of the centerline's segments, mm (read-only)."""
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        seg.setflags(write=False)
        return seg

    @property
    def mean_radius(self) -> float:
        return float(self.radii.mean())

    def with_landmark(self, landmark: FloatArray | None) -> Branch:
        return replace(self, landmark=None if landmark is None else np.asarray(landmark))


@dataclass(frozen=True)
class ClosestPoints:
    """Closest centerline points for a batch of query points (all arrays length N).

    Attributes:
        branch_index: (N,) int, index into ``CenterlineTree.names``.
        distance: (N,) float64, mm, Euclidean distance to the centerline.
        arclength: (N,) float64, mm, from the branch start to the closest point.
        insertion_depth: (N,) float64 in [0, 1], arclength / branch length.
        point: (N, 3) float64, mm, the closest centerline point.
        tangent: (N, 3) float64, unit, distal direction of the centerline there.
        radius: (N,) float64, mm, lumen radius interpolated there.
    """

    branch_index: IntArray
    distance: FloatArray
    arclength: FloatArray
    insertion_depth: FloatArray
    point: FloatArray
    tangent: FloatArray
    radius: FloatArray


class CenterlineTree:
    """A validated, immutable tree of :class:`Branch` objects with vectorized queries.

    Raises:
        InvalidAirwayMap: on duplicate names, a missing or inconsistent parent or
            child link, cycles, several roots, polylines with fewer than two points,
            radii that do not match the points or are not positive, non-finite values.
    """

    def __init__(self, branches: Sequence[Branch], orientation: str | None = None,
                 units: str = "mm") -> None:
        if units != "mm":
            raise InvalidAirwayMap(f"centerline units must be 'mm', got {units!r}")
        if orientation not in (None, "RAS", "LPS"):
            raise InvalidAirwayMap(
                f"orientation must be 'RAS', 'LPS' or null, got {orientation!r}")
        self.orientation = orientation
        self.units = units
        _validate(branches)
        self._branches: dict[str, Branch] = {b.name: b for b in branches}
        self.names: tuple[str, ...] = tuple(b.name for b in branches)
        self._index = {n: i for i, n in enumerate(self.names)}
        self.root: str = next(b.name for b in branches if b.parent is None)
        self._build_segments()

    # -- container protocol ---------------------------------------------------------
    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[Branch]:
        return (self._branches[n] for n in self.names)

    def __contains__(self, name: object) -> bool:
        return name in self._branches

    def __getitem__(self, name: str) -> Branch:
        try:
            return self._branches[name]
        except KeyError:
            raise UnknownBranch(f"unknown branch {name!r}; this tree has {len(self)} "
                                f"branches, e.g. {', '.join(self.names[:5])}") from None

    def index(self, name: str) -> int:
        self[name]  # raises UnknownBranch
        return self._index[name]

    # -- topology ---------------------------------------------------------------------
    def children(self, name: str) -> tuple[str, ...]:
        return self[name].children

    def parent(self, name: str) -> str | None:
        return self[name].parent

    def ancestors(self, name: str) -> list[str]:
        """Names from the parent up to the root (nearest first)."""
        out: list[str] = []
        parent = self[name].parent
        while parent is not None:
            out.append(parent)
            parent = self._branches[parent].parent
        return out

    def descendants(self, name: str) -> list[str]:
        """All branches below ``name``, depth first."""
        out: list[str] = []
        stack = list(reversed(self[name].children))
        while stack:
            n = stack.pop()
            out.append(n)
            stack.extend(reversed(self._branches[n].children))
        return out

    def path_between(self, a: str, b: str) -> list[str]:
        """Branch names on the tree path from ``a`` to ``b``, both included."""
        up_a = [a, *self.ancestors(a)]
        up_b = [b, *self.ancestors(b)]
        common = next(n for n in up_a if n in set(up_b))
        return up_a[: up_a.index(common) + 1] + list(reversed(up_b[: up_b.index(common)]))

    def with_landmarks(self, landmarks: dict[str, FloatArray | None]) -> CenterlineTree:
        """A copy whose branches carry the given landmark points."""
        return CenterlineTree(
            [b.with_landmark(landmarks.get(b.name, b.landmark)) for b in self],
            orientation=self.orientation, units=self.units)

    def bounds(self) -> FloatArray:
        """(2, 3) min and max corner of all centerline points, mm."""
        pts = np.concatenate([b.points for b in self])
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    # -- geometry -------------------------------------------------------------------
    def _build_segments(self) -> None:
        a, b, br, s0, r0, r1 = [], [], [], [], [], []
        self._lengths = np.zeros(len(self.names))
        for i, name in enumerate(self.names):
            branch = self._branches[name]
            s = branch.arclength
            self._lengths[i] = s[-1]
            a.append(branch.points[:-1])
            b.append(branch.points[1:])
            br.append(np.full(len(branch.points) - 1, i))
            s0.append(s[:-1])
            r0.append(branch.radii[:-1])
            r1.append(branch.radii[1:])
        self._seg_a = np.concatenate(a)
        self._seg_b = np.concatenate(b)
        self._seg_branch = np.concatenate(br).astype(np.int64)
        self._seg_s0 = np.concatenate(s0)
        self._seg_r0 = np.concatenate(r0)
        self._seg_r1 = np.concatenate(r1)
        d = self._seg_b - self._seg_a
        self._seg_len = np.linalg.norm(d, axis=1)
        self._seg_dir = d / np.maximum(self._seg_len, 1e-12)[:, None]

    @property
    def lengths(self) -> FloatArray:
        """(B,) branch lengths in the order of ``names``, mm."""
        return self._lengths.copy()

    def _closest(self, points: FloatArray, seg_mask: NDArray[np.bool_] | None) -> ClosestPoints:
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if seg_mask is not None:
            idx = np.flatnonzero(seg_mask)
        elif len(q) and len(self._seg_a) > _PREFILTER_SEGMENTS:
            idx = self._candidate_segments(q)
        else:
            idx = np.arange(len(self._seg_a))
        a, u, ln = self._seg_a[idx], self._seg_dir[idx], self._seg_len[idx]
        best = np.empty(len(q), dtype=np.int64)
        best_t = np.empty(len(q))
        best_d = np.empty(len(q))
        chunk = max(1, 2_000_000 // max(len(idx), 1))
        for start in range(0, len(q), chunk):
            qq = q[start:start + chunk]
            # per coordinate, summed as the einsums this replaced: every (point,
            # segment) value is bit for bit the same, whichever segments are searched
            rel = [qq[:, None, k] - a[None, :, k] for k in range(3)]
            t = np.clip(einsum_sum3(*(rel[k] * u[None, :, k] for k in range(3))),
                        0.0, ln[None, :])
            diff = [rel[k] - t * u[None, :, k] for k in range(3)]
            d2 = einsum_sum3(*(diff[k] * diff[k] for k in range(3)))
            j = np.argmin(d2, axis=1)
            rows = np.arange(len(qq))
            best[start:start + chunk] = idx[j]
            best_t[start:start + chunk] = t[rows, j]
            best_d[start:start + chunk] = np.sqrt(d2[rows, j])
        bi = self._seg_branch[best]
        arclength = self._seg_s0[best] + best_t
        frac = best_t / np.maximum(self._seg_len[best], 1e-12)
        radius = self._seg_r0[best] * (1 - frac) + self._seg_r1[best] * frac
        depth = np.clip(arclength / np.maximum(self._lengths[bi], 1e-12), 0.0, 1.0)
        return ClosestPoints(
            branch_index=bi, distance=best_d, arclength=arclength, insertion_depth=depth,
            point=self._seg_a[best] + best_t[:, None] * self._seg_dir[best],
            tangent=self._seg_dir[best].copy(), radius=radius)

    @cached_property
    def _midpoint_index(self) -> tuple[cKDTree, float]:
        """A k-d tree of the segments' midpoints, and the longest half segment."""
        mid = 0.5 * (self._seg_a + self._seg_b)
        return cKDTree(mid), float(0.5 * self._seg_len.max())

    def _candidate_segments(self, q: FloatArray) -> NDArray[np.int64]:
        """Indices, ascending, of the segments that can be closest to any of the (N, 3)
        points ``q``: a segment's midpoint lies on it, so the closest segment is no
        farther than the nearest midpoint ``d0``, and its own midpoint lies within
        ``d0`` plus half its length. A margin far above rounding keeps ties and
        near-ties in, so the search gives the answer of the whole tree."""
        index, half = self._midpoint_index
        d0, _ = index.query(q, k=1)
        margin = 1e-9 * (1.0 + float(np.abs(q).max()))
        hits = index.query_ball_point(q, d0 + half + margin, return_sorted=False)
        return np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]))

    def closest(self, points: FloatArray, segments: NDArray[np.bool_] | None = None
                ) -> ClosestPoints:
        """Closest centerline point over the whole tree for (N, 3) points, mm.

        ``segments`` (from :meth:`segments_near`) restricts the search to part of the
        tree, for many queries around one place.
        """
        return self._closest(points, segments)

    def segments_near(self, center: FloatArray, radius: float) -> NDArray[np.bool_]:
        """Mask of the centerline segments within ``radius`` mm of ``center`` (3,),
        for many :meth:`closest` queries around one place: a query point ``q`` gets
        the whole tree's answer when ``|q - center| + distance(q, tree) <= radius``.
        Never empty: when no segment is that close, all are kept."""
        c = np.asarray(center, dtype=np.float64).reshape(3)
        rel = c - self._seg_a
        t = np.clip(np.einsum("mk,mk->m", rel, self._seg_dir), 0.0, self._seg_len)
        d = np.linalg.norm(rel - t[:, None] * self._seg_dir, axis=1)
        mask = d <= radius
        return mask if mask.any() else np.ones(len(d), dtype=bool)

    def closest_on_branch(self, points: FloatArray, name: str) -> ClosestPoints:
        """Closest point on one branch's centerline for (N, 3) points, mm."""
        return self._closest(points, self._seg_branch == self.index(name))

    def nearest_branch(self, points: FloatArray) -> tuple[list[str], FloatArray]:
        """Name of the branch whose centerline is nearest each of (N, 3) points,
        and the (N,) distance to it, mm."""
        c = self.closest(points)
        return [self.names[i] for i in c.branch_index], c.distance

    def locate(self, points: FloatArray) -> tuple[list[str], FloatArray]:
        """Point -> (branch, insertion depth p in [0, 1]) for (N, 3) points:
        the nearest branch and the normalized arclength of the closest point on it."""
        c = self.closest(points)
        return [self.names[i] for i in c.branch_index], c.insertion_depth

    def _arclength_at(self, name: str, p: float | FloatArray
                      ) -> tuple[Branch, FloatArray, FloatArray]:
        """The branch, its cumulative arclength, and depth ``p`` (clipped) as arclength, mm."""
        branch = self[name]
        s = branch.arclength
        return branch, s, np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0) * s[-1]

    def point_at_depth(self, name: str, p: float | FloatArray) -> FloatArray:
        """Centerline point(s) at normalized insertion depth ``p`` along ``name``.

        Args:
            p: scalar or (N,) in [0, 1] (values outside are clipped).
        Returns:
            (3,) for a scalar ``p``, else (N, 3); mm, CT frame.
        """
        branch, s, target = self._arclength_at(name, p)
        out = np.stack([np.interp(target, s, branch.points[:, k]) for k in range(3)], axis=-1)
        return out

    def tangent_at_depth(self, name: str, p: float | FloatArray) -> FloatArray:
        """Unit distal tangent(s) of the centerline at depth ``p``, shaped as
        :meth:`point_at_depth`."""
        branch, s, target = self._arclength_at(name, p)
        seg = np.clip(np.searchsorted(s, target, side="right") - 1, 0, len(s) - 2)
        d = branch.points[seg + 1] - branch.points[seg]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def radius_at_depth(self, name: str, p: float | FloatArray) -> FloatArray:
        branch, s, target = self._arclength_at(name, p)
        return np.interp(target, s,
                         branch.radii)


def _validate(branches: Sequence[Branch]) -> None:
    problems: list[str] = []
    if not branches:
        raise InvalidAirwayMap("centerline tree has no branches")
    names = [b.name for b in branches]
    seen: set[str] = set()
    dups = sorted({n for n in names if n in seen or seen.add(n)})  # type: ignore[func-returns-value]
    if dups:
        problems.append(f"duplicate branch names: {', '.join(dups)}")
    by_name = {b.name: b for b in branches}
    roots = [b.name for b in branches if b.parent is None]
    if len(roots) != 1:
        problems.append(f"tree needs exactly one root (parent null), found {len(roots)}"
                        + (f": {', '.join(roots)}" if roots else ""))
    for b in branches:
        if not b.name or not isinstance(b.name, str):
            problems.append("a branch has an empty name")
        pts = b.points
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            problems.append(f"branch {b.name}: points must be (N, 3) with N >= 2, "
                            f"got shape {pts.shape}")
            continue
        if not np.all(np.isfinite(pts)):
            problems.append(f"branch {b.name}: points contain NaN or infinity")
        if b.radii.shape != (len(pts),):
            problems.append(f"branch {b.name}: {len(b.radii)} radii for {len(pts)} points")
        elif not np.all(np.isfinite(b.radii)) or np.any(b.radii <= 0):
            problems.append(f"branch {b.name}: radii must be finite and > 0")
        if np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() <= 0:
            problems.append(f"branch {b.name}: centerline has zero length")
        if b.parent is not None and b.parent not in by_name:
            problems.append(f"branch {b.name}: parent {b.parent!r} is not in the tree")
        for c in b.children:
            if c not in by_name:
                problems.append(f"branch {b.name}: child {c!r} is not in the tree")
            elif by_name[c].parent != b.name:
                problems.append(f"branch {b.name} lists child {c} whose parent is "
                                f"{by_name[c].parent!r}")
        if b.parent in by_name and b.name not in by_name[b.parent].children:
            problems.append(f"branch {b.name}: parent {b.parent} does not list it as a child")
    if problems:
        raise InvalidAirwayMap(problems)
    # cycles: walk up from every branch; a walk longer than the tree is a cycle
    for b in branches:
        node: str | None = b.name
        steps = 0
        while node is not None:
            node = by_name[node].parent
            steps += 1
            if steps > len(branches):
                raise InvalidAirwayMap(f"centerline tree has a cycle through branch {b.name}")
    root = roots[0]
    reached = {root}
    stack = [root]
    while stack:
        for c in by_name[stack.pop()].children:
            if c in reached:
                raise InvalidAirwayMap(f"centerline tree has a cycle through branch {c}")
            reached.add(c)
            stack.append(c)
    missing = [n for n in names if n not in reached]
    if missing:
        raise InvalidAirwayMap(f"branches not connected to the root {root}: "
                               f"{', '.join(missing[:10])}")
    for b in branches:
        if b.parent is not None and b.generation != by_name[b.parent].generation + 1:
            raise InvalidAirwayMap(
                f"branch {b.name}: generation {b.generation} but parent {b.parent} has "
                f"generation {by_name[b.parent].generation}")
