"""Checks that an airway map is usable, and the mesh repair that is offered (never
applied silently) when it is not.

Mesh checks (:func:`find_mesh_problems`, typed; :func:`check_mesh`, their
messages): open edges, non-manifold edges, inconsistent winding, inverted faces
(negative volume), degenerate and duplicate faces, several connected components,
units that are obviously not millimetres.

Map checks (:func:`validate_map`) add the centerline against the mesh
(:func:`check_centerline`):

- a branch is flagged when more than ``OUTSIDE_TOLERANCE`` (20 %) of its centerline
  points lie outside the lumen. A few points may graze the wall (a tight bend, the
  bifurcation region, segmentation noise); a fifth of a branch outside means the
  centerline does not belong to this mesh or is badly misplaced;
- the whole centerline is flagged as far from the mesh when more than half of its
  points lie outside the mesh bounding box grown by ``FAR_MARGIN`` mm (a different
  frame, RAS against LPS, or an offset).

Centerline checks need a sound mesh: when the mesh has problems they run against
the repaired mesh if the repair fixes it, and are skipped otherwise.

The same checks on files, and the repair written to a file, are in
:mod:`breathvl.airway.file_checks`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
import trimesh

from breathvl.airway.map import AirwayMap
from breathvl.airway.raycast import RayCaster
from breathvl.airway.tree import CenterlineTree
from breathvl.errors import InvalidAirwayMap

OUTSIDE_TOLERANCE = 0.20
FAR_MARGIN = 5.0
METRES_DIAGONAL = 1.0  # mm; a bounding-box diagonal below this is a mesh in metres
MAX_DIAGONAL = 2000.0  # mm; a human airway is far smaller
DEGENERATE_AREA = 1e-12  # mm^2


def _edge_counts(mesh: trimesh.Trimesh) -> np.ndarray:
    if len(mesh.faces) == 0:
        return np.zeros(0, dtype=np.int64)
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return counts


def _component_sizes(mesh: trimesh.Trimesh) -> np.ndarray:
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency,
                                                      node_count=len(mesh.faces))
    return np.sort(np.bincount(labels))[::-1]


class MeshProblemKind(Enum):
    """What is wrong with a mesh (one kind per check of :func:`find_mesh_problems`)."""

    NO_TRIANGLES = "no triangles"
    OPEN_EDGES = "open edges"
    NON_MANIFOLD_EDGES = "non-manifold edges"
    INCONSISTENT_WINDING = "inconsistent winding"
    DEGENERATE_FACES = "degenerate faces"
    DUPLICATE_FACES = "duplicate faces"
    SEVERAL_COMPONENTS = "several components"
    INVERTED_FACES = "inverted faces"
    UNITS_LOOK_LIKE_METRES = "units look like metres"
    UNITS_TOO_LARGE = "units too large"


#: the kinds that say the units are not mm (the bounding box's size)
UNIT_KINDS = frozenset({MeshProblemKind.UNITS_LOOK_LIKE_METRES, MeshProblemKind.UNITS_TOO_LARGE})
#: the kinds that say the surface is not closed (it has no inside)
OPEN_SURFACE_KINDS = frozenset({MeshProblemKind.NO_TRIANGLES, MeshProblemKind.OPEN_EDGES,
                                MeshProblemKind.NON_MANIFOLD_EDGES})


@dataclass(frozen=True)
class MeshProblem:
    """One problem of a mesh: its kind, and the line that tells the user."""

    kind: MeshProblemKind
    message: str


def find_mesh_problems(mesh: trimesh.Trimesh) -> list[MeshProblem]:
    """Problems of an airway surface (mm, inside = lumen, outward normals), in a
    fixed order; empty when the mesh is fine."""
    K = MeshProblemKind
    problems: list[MeshProblem] = []
    if len(mesh.faces) == 0:
        return [MeshProblem(K.NO_TRIANGLES, "mesh has no triangles")]
    counts = _edge_counts(mesh)
    n_open = int((counts == 1).sum())
    n_nonmanifold = int((counts > 2).sum())
    if n_open:
        problems.append(MeshProblem(K.OPEN_EDGES,
                                    f"mesh has {n_open} open edges (holes in the surface)"))
    if n_nonmanifold:
        problems.append(MeshProblem(K.NON_MANIFOLD_EDGES,
                                    f"mesh has {n_nonmanifold} non-manifold edges (shared "
                                    "by more than two faces)"))
    # a directed edge used twice means two neighbours disagree on the winding
    _, dcounts = np.unique(mesh.edges, axis=0, return_counts=True)
    n_flipped = int((dcounts > 1).sum())
    if n_flipped:
        problems.append(MeshProblem(K.INCONSISTENT_WINDING,
                                    f"mesh winding is inconsistent across {n_flipped} edges"))
    n_degen = int((mesh.area_faces <= DEGENERATE_AREA).sum())
    if n_degen:
        problems.append(MeshProblem(K.DEGENERATE_FACES,
                                    f"mesh has {n_degen} degenerate (zero-area) faces"))
    n_dup = len(mesh.faces) - len(np.unique(np.sort(mesh.faces, axis=1), axis=0))
    if n_dup:
        problems.append(MeshProblem(K.DUPLICATE_FACES, f"mesh has {n_dup} duplicate faces"))
    sizes = _component_sizes(mesh)
    if len(sizes) > 1:
        problems.append(MeshProblem(
            K.SEVERAL_COMPONENTS,
            f"mesh has {len(sizes)} connected components (faces: "
            f"{', '.join(str(int(s)) for s in sizes[:5])}"
            f"{', ...' if len(sizes) > 5 else ''}); the airway is one surface"))
    if not n_open and not n_nonmanifold and not n_flipped:
        volume = float(mesh.volume)
        if volume < 0:
            problems.append(MeshProblem(
                K.INVERTED_FACES,
                f"mesh faces are inverted (volume {volume:.1f} mm^3 < 0): "
                "normals point into the lumen instead of out of it"))
    diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    if diag < METRES_DIAGONAL:
        problems.append(MeshProblem(
            K.UNITS_LOOK_LIKE_METRES,
            f"mesh bounding-box diagonal is {diag:.3g}, which looks like "
            "metres: scale by 1000 (--scale 1000)"))
    elif diag > MAX_DIAGONAL:
        problems.append(MeshProblem(
            K.UNITS_TOO_LARGE,
            f"mesh bounding-box diagonal is {diag:.4g} mm, too large for an "
            "airway: the units are not mm (micrometres? scale by 0.001)"))
    return problems


def check_mesh(mesh: trimesh.Trimesh) -> list[str]:
    """The messages of :func:`find_mesh_problems`: one line per problem, empty when
    the mesh is fine."""
    return [p.message for p in find_mesh_problems(mesh)]


def check_centerline(tree: CenterlineTree, mesh: trimesh.Trimesh,
                     raycaster: RayCaster | None = None) -> list[str]:
    """Problems of a centerline tree against a sound mesh (see module docstring)."""
    problems: list[str] = []
    pts = np.concatenate([b.points for b in tree])
    lo, hi = mesh.bounds[0] - FAR_MARGIN, mesh.bounds[1] + FAR_MARGIN
    outside_box = ~np.all((pts >= lo) & (pts <= hi), axis=1)
    if outside_box.mean() > 0.5:
        offset = np.linalg.norm(pts.mean(axis=0) - mesh.bounds.mean(axis=0))
        problems.append(
            f"centerline is far from the mesh: {100 * outside_box.mean():.0f} % of its "
            f"points lie outside the mesh bounding box (centres {offset:.1f} mm apart); "
            "different frame (RAS vs LPS?) or units")
        return problems
    rc = raycaster or RayCaster(mesh)
    inside = rc.contains(pts)
    bad: list[str] = []
    start = 0
    for b in tree:
        n = len(b.points)
        frac = 1.0 - inside[start:start + n].mean()
        start += n
        if frac > OUTSIDE_TOLERANCE:
            bad.append(f"{b.name} ({100 * frac:.0f} %)")
    if bad:
        problems.append(
            f"centerline of {len(bad)} of {len(tree)} branches lies outside the mesh "
            f"(more than {100 * OUTSIDE_TOLERANCE:.0f} % of points; "
            f"{100 * (1 - inside.mean()):.1f} % of all points): "
            f"{', '.join(bad[:10])}{', ...' if len(bad) > 10 else ''}")
    return problems


def repair_mesh(mesh: trimesh.Trimesh, scale: float = 1.0) -> trimesh.Trimesh:
    """A repaired copy of ``mesh``: scaled by ``scale``, vertices merged, degenerate
    and duplicate faces removed, largest connected component kept, holes filled
    (fan from each boundary loop's centroid), winding made consistent and normals
    pointed out of the lumen (positive volume). The input is not modified."""
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64) * scale,
                        np.asarray(mesh.faces), process=False)
    m.merge_vertices()
    keep = m.area_faces > DEGENERATE_AREA
    keep &= m.faces[:, 0] != m.faces[:, 1]
    keep &= m.faces[:, 1] != m.faces[:, 2]
    keep &= m.faces[:, 0] != m.faces[:, 2]
    m.update_faces(keep)
    _, first = np.unique(np.sort(m.faces, axis=1), axis=0, return_index=True)
    m.update_faces(np.sort(first))
    m.remove_unreferenced_vertices()
    if len(m.faces) == 0:
        return m
    labels = trimesh.graph.connected_component_labels(m.face_adjacency,
                                                      node_count=len(m.faces))
    m.update_faces(labels == np.argmax(np.bincount(labels)))
    m.remove_unreferenced_vertices()
    trimesh.repair.fix_winding(m)
    m = _fill_holes(m)
    trimesh.repair.fix_winding(m)
    if m.is_watertight and m.volume < 0:
        m.invert()
    return trimesh.Trimesh(m.vertices.copy(), m.faces.copy(), process=False)


def _fill_holes(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """Close each simple boundary loop with a fan around a new centroid vertex."""
    counts_edges, inverse = np.unique(m.edges_sorted, axis=0, return_inverse=True)
    counts = np.bincount(inverse.reshape(-1), minlength=len(counts_edges))
    boundary = m.edges[counts[inverse.reshape(-1)] == 1]  # directed, as wound by faces
    if len(boundary) == 0:
        return m
    nxt: dict[int, int] = {}
    for a, b in boundary:
        if a in nxt:  # a vertex on two boundary loops: not a simple hole
            return m
        nxt[int(a)] = int(b)
    vertices: list[np.ndarray] = [np.asarray(m.vertices)]
    faces: list[np.ndarray] = [np.asarray(m.faces)]
    n_vert = len(m.vertices)
    seen: set[int] = set()
    for start in list(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            if v in seen or v not in nxt:
                return m
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        ring = np.asarray(loop)
        vertices.append(m.vertices[ring].mean(axis=0, keepdims=True))
        # boundary edge a->b belongs to a face wound a->b; the new face runs b->a
        faces.append(np.stack([np.roll(ring, -1), ring, np.full(len(ring), n_vert)], axis=1))
        n_vert += 1
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)


def _repair_hint(amap: AirwayMap) -> str:
    src = amap.meta.get("mesh", "IN")
    return f"run `breathvl map repair --mesh {src} --out OUT`"


def validate_map(amap: AirwayMap) -> None:
    """Raise InvalidAirwayMap listing every problem of ``amap``.

    When the mesh has problems that :func:`repair_mesh` fixes, the exception's
    ``repaired`` holds the repaired mesh and the messages say how to apply the
    repair; the map itself is never changed.
    """
    found = find_mesh_problems(amap.mesh)
    mesh_problems = [p.message for p in found]
    repaired = None
    if mesh_problems:
        candidate = repair_mesh(amap.mesh)
        if not check_mesh(candidate):
            repaired = candidate
            mesh_problems = [f"{p}; {_repair_hint(amap)}" for p in mesh_problems]
        else:
            scale = 1000.0 if any(p.kind is MeshProblemKind.UNITS_LOOK_LIKE_METRES
                                  for p in found) else 1.0
            if scale != 1.0 and not check_mesh(repair_mesh(amap.mesh, scale)):
                src = amap.meta.get("mesh", "IN")
                mesh_problems.append(f"run `breathvl map repair --mesh {src} --scale 1000 "
                                     "--out OUT` (and scale the centerline likewise)")
        problems = mesh_problems
        if repaired is not None:
            problems += [f"{p} (checked against the repaired mesh)"
                         for p in check_centerline(amap.tree, repaired)]
        else:
            problems.append("centerline not checked against the mesh until the mesh "
                            "problems above are fixed")
    else:
        problems = check_centerline(amap.tree, amap.mesh, amap.raycaster)
    if problems:
        raise InvalidAirwayMap(problems, repaired=repaired)
