"""A centerline tree from root-to-leaf polylines (VMTK / 3D Slicer "Extract
centerline" exports: one OBJ per path, ``v`` lines and one ``l`` polyline).

Construction (:func:`tree_from_polylines`):

1. Orientation: the root end is the end the paths share. Each path is flipped so
   that it starts at the end nearest the common start.
2. Resampling: each path is resampled every ``step`` mm (0.5) from its start.
3. Shared prefixes: for two paths, the shared length is the arclength at which one
   first moves more than ``tolerance`` mm (1.0) from the other, backed off to the
   last sample still within ``tolerance / 4`` (where they really separate).
   Complete-linkage clustering of the shared lengths gives a consistent hierarchy
   (a group of paths splits at the smallest shared length among its members, so
   gradual, noisy separations cannot chain); splits less than ``tolerance`` mm
   apart merge into one multifurcation. A branch's points are those of the
   longest path in its group; children start exactly at the parent's last point.
4. Spurs: leaf branches shorter than ``min_spur`` mm (3.0) are dropped; a branch
   left with one child is merged with it.
5. Radii: the median distance to the mesh surface along 12 rays perpendicular to
   the centerline at each point (1.0 mm everywhere when no mesh is given).
6. Names: hierarchical, no anatomy: the root is ``B``, its children ``B.1``,
   ``B.2``, ... ordered by the number of leaves below them (most first), then by
   length (longest first); grandchildren ``B.1.1`` and so on. Generation = depth.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.cluster.hierarchy import linkage
from scipy.spatial import cKDTree
from scipy.spatial.distance import squareform

from breathvl.airway.map import AirwayMap
from breathvl.airway.raycast import RayCaster
from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.errors import InvalidAirwayMap

FloatArray = NDArray[np.float64]


def read_polyline_obj(path: str | Path) -> FloatArray:
    """(N, 3) float64 points of the polyline in an OBJ file, in the order of its
    ``l`` line(s) (OBJ indices are 1-based; negative ones count from the end);
    the ``v`` order when there is no ``l`` line.

    Raises:
        InvalidAirwayMap: missing file, no vertices, an index out of range.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidAirwayMap(f"polyline file {p} does not exist")
    verts: list[list[float]] = []
    order: list[int] = []
    try:
        for line in p.read_text(errors="replace").splitlines():
            words = line.split()
            if not words:
                continue
            if words[0] == "v":
                verts.append([float(w) for w in words[1:4]])
            elif words[0] == "l":
                idx = [int(w.split("/")[0]) for w in words[1:]]
                if order and idx and order[-1] == (idx[0] if idx[0] > 0 else idx[0]):
                    idx = idx[1:]
                order.extend(idx)
    except ValueError as e:
        raise InvalidAirwayMap(f"{p}: not a polyline OBJ: {e}") from None
    if not verts:
        raise InvalidAirwayMap(f"{p}: no vertices ('v' lines)")
    v = np.asarray(verts, dtype=np.float64)
    if not order:
        return v
    raw = np.asarray(order, dtype=np.int64)
    rows = np.where(raw > 0, raw - 1, len(v) + raw)
    if rows.min() < 0 or rows.max() >= len(v):
        raise InvalidAirwayMap(f"{p}: 'l' index out of range 1..{len(v)}")
    return v[rows]


def _resample(points: FloatArray, step: float) -> FloatArray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    n = max(int(np.ceil(s[-1] / step)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1)


def _orient(polylines: list[FloatArray]) -> list[FloatArray]:
    firsts = np.stack([p[0] for p in polylines])
    lasts = np.stack([p[-1] for p in polylines])
    spread_first = np.median(np.linalg.norm(firsts - np.median(firsts, axis=0), axis=1))
    spread_last = np.median(np.linalg.norm(lasts - np.median(lasts, axis=0), axis=1))
    root = np.median(firsts if spread_first <= spread_last else lasts, axis=0)
    return [p if np.linalg.norm(p[0] - root) <= np.linalg.norm(p[-1] - root) else p[::-1]
            for p in polylines]


def _shared_length(paths: list[FloatArray], step: float, tolerance: float) -> FloatArray:
    """(P, P) arclength, mm, over which two paths coincide (see module docstring)."""
    n = len(paths)
    kd = [cKDTree(p) for p in paths]
    shared = np.zeros((n, n))
    for i in range(n):
        shared[i, i] = (len(paths[i]) - 1) * step
        for j in range(n):
            if i == j:
                continue
            d, _ = kd[j].query(paths[i])
            far = np.flatnonzero(d > tolerance)
            if len(far) == 0:
                shared[i, j] = (len(paths[i]) - 1) * step
                continue
            close = np.flatnonzero(d[:far[0]] <= tolerance / 4)
            k = int(close[-1]) if len(close) else int(far[0])
            shared[i, j] = k * step
    return np.minimum(shared, shared.T)


@dataclass
class _Node:
    points: FloatArray
    children: list[_Node] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def leaves(self) -> int:
        return 1 if not self.children else sum(c.leaves() for c in self.children)


def _build(paths: list[FloatArray], shared: FloatArray, step: float,
           tolerance: float) -> _Node:
    """The branch tree of the paths: complete-linkage clustering of the shared
    lengths makes them a consistent hierarchy (a group splits at the smallest shared
    length among its members); splits less than ``tolerance`` mm apart are merged
    into one multifurcation."""
    n = len(paths)
    ends = np.array([(len(p) - 1) * step for p in paths])
    # cluster: groups as member lists with the arclength where they split
    groups: list[tuple[list[int], float, list[int]]] = [([i], ends[i], []) for i in range(n)]
    if n > 1:
        top = float(shared.max())
        dist = top - shared
        np.fill_diagonal(dist, 0.0)
        z = linkage(squareform(dist, checks=False), method="complete")
        for a, b, h, _ in z:
            ga, gb = groups[int(a)], groups[int(b)]
            groups.append((ga[0] + gb[0], top - float(h), [int(a), int(b)]))

    def make(g: int, start: float) -> _Node:
        members, split, kids = groups[g]
        ref = max(members, key=lambda i: len(paths[i]))
        # flatten children that split within tolerance of this split
        flat: list[int] = []
        stack = list(kids)
        while stack:
            k = stack.pop()
            if groups[k][2] and groups[k][1] - split < tolerance:
                stack.extend(groups[k][2])
            else:
                flat.append(k)
        k0 = int(round(start / step))
        k1 = max(int(round(split / step)), k0 + 1) if flat else len(paths[ref]) - 1
        k1 = min(k1, len(paths[ref]) - 1)
        node = _Node(paths[ref][k0:k1 + 1])
        if len(node.points) < 2:
            node.points = np.stack([paths[ref][k0], paths[ref][k0]])
        for k in flat:
            child = make(k, k1 * step)
            child.points = np.concatenate([node.points[-1:], child.points[1:]])
            node.children.append(child)
        return node

    return make(len(groups) - 1, 0.0)


def _prune(node: _Node, min_spur: float) -> _Node:
    node.children = [_prune(c, min_spur) for c in node.children]
    node.children = [c for c in node.children if c.children or c.length >= min_spur]
    if len(node.children) == 1:
        only = node.children[0]
        node.points = np.concatenate([node.points, only.points[1:]])
        node.children = only.children
    return node


def branch_radii(points: FloatArray, raycaster: RayCaster, rays: int = 12) -> FloatArray:
    """(N,) mm: median distance from each centerline point to the surface along
    ``rays`` directions perpendicular to the local tangent."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    helper = np.where(np.abs(tangent[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(tangent, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(tangent, e1)
    ang = np.linspace(0, 2 * np.pi, rays, endpoint=False)
    dirs = (np.cos(ang)[None, :, None] * e1[:, None, :]
            + np.sin(ang)[None, :, None] * e2[:, None, :]).reshape(-1, 3)
    origins = np.repeat(points, rays, axis=0)
    dist, _ = raycaster.cast(origins, dirs)
    dist = dist.reshape(len(points), rays)
    dist[~np.isfinite(dist)] = np.nan
    with warnings.catch_warnings():  # points with no hit at all: all-NaN rows
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(dist, axis=1)
    fallback = np.nanmedian(med) if np.isfinite(med).any() else 1.0
    med = np.where(np.isfinite(med), med, fallback)
    return np.maximum(med, 0.1)


def tree_from_polylines(polylines: list[FloatArray], mesh: trimesh.Trimesh | None,
                        orientation: str | None = "LPS", step: float = 0.5,
                        tolerance: float = 1.0, min_spur: float = 3.0) -> CenterlineTree:
    """A CenterlineTree from root-to-leaf polylines ((N_i, 3) float64, mm, CT frame);
    see the module docstring for the construction and the naming.

    Raises:
        InvalidAirwayMap: no polylines, or a polyline with fewer than two points.
    """
    if not polylines:
        raise InvalidAirwayMap("no centerline polylines given")
    polys = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in polylines]
    for i, p in enumerate(polys):
        if len(p) < 2 or np.linalg.norm(np.diff(p, axis=0), axis=1).sum() <= 0:
            raise InvalidAirwayMap(f"polyline {i} has fewer than two distinct points")
    paths = [_resample(p, step) for p in _orient(polys)]
    shared = _shared_length(paths, step, tolerance)
    root = _prune(_build(paths, shared, step, tolerance), min_spur)
    caster = RayCaster(mesh) if mesh is not None else None
    branches: list[Branch] = []

    def emit(node: _Node, name: str, parent: str | None, depth: int) -> None:
        kids = sorted(node.children, key=lambda c: (-c.leaves(), -c.length))
        names = [f"{name}.{i + 1}" for i in range(len(kids))]
        radii = (branch_radii(node.points, caster) if caster is not None
                 else np.ones(len(node.points)))
        branches.append(Branch(name, parent, tuple(names), depth, node.points, radii))
        for kid, kid_name in zip(kids, names, strict=True):
            emit(kid, kid_name, name, depth + 1)

    emit(root, "B", None, 0)
    return CenterlineTree(branches, orientation=orientation)


def map_from_polylines(mesh_path: str | Path, polyline_paths: list[str | Path],
                       out_dir: str | Path | None = None, orientation: str = "LPS"
                       ) -> AirwayMap:
    """Read a mesh and root-to-leaf polyline OBJs, build the tree, compute the
    landmarks, validate the map and, with ``out_dir``, write ``airway.ply`` and
    ``centerline.json`` there.

    Raises:
        InvalidAirwayMap: unreadable inputs or a map that does not validate.
    """
    from breathvl.airway.io import read_mesh, save_map
    from breathvl.airway.landmarks import compute_landmarks
    from breathvl.airway.validation import validate_map

    mesh = read_mesh(mesh_path)
    polylines = [read_polyline_obj(p) for p in polyline_paths]
    tree = tree_from_polylines(polylines, mesh, orientation)
    amap = AirwayMap(mesh, tree, {"mesh": str(mesh_path),
                                  "polylines": [str(p) for p in polyline_paths]})
    validate_map(amap)
    amap = AirwayMap(mesh, compute_landmarks(amap), amap.meta)
    if out_dir is not None:
        save_map(out_dir, amap)
    return amap
