"""The airway surface of a volume: marching cubes, smoothing, decimation.

:func:`mesh_from_volume` pads the mask with background, blurs it slightly
(Gaussian, ``blur`` voxels) so marching cubes at level 0.5 gives the surface
half-way between lumen and background voxel centres without staircase steps,
maps the vertices to world millimetres through the affine, keeps the largest
connected piece, smooths it (HC-Laplacian, which barely shrinks thin branches;
see :func:`smooth_and_decimate`) and decimates it to the rendering budget with
fast-simplification. The result follows the map convention: one closed
component, consistent winding, outward normals (positive volume), and passes
:func:`breathvl.airway.validation.check_mesh` (but for its units line: a surface
in metres is still meshed, and the tree's checks say which ``--scale`` to use).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage

from breathvl.airway.build.volume import AirwayVolume
from breathvl.airway.validation import UNIT_KINDS, find_mesh_problems
from breathvl.errors import InvalidAirwayMap

MAX_FACES = 120_000


def _largest_piece(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency,
                                                      node_count=len(mesh.faces))
    counts = np.bincount(labels)
    if len(counts) <= 1:
        return mesh
    m = mesh.copy()
    m.update_faces(labels == np.argmax(counts))
    m.remove_unreferenced_vertices()
    return m


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh


def _problems(mesh: trimesh.Trimesh) -> list[str]:
    """check_mesh's problems but its units line (the units are the tree's check,
    :mod:`breathvl.airway.build.checks`, not a surface defect)."""
    return [p.message for p in find_mesh_problems(mesh) if p.kind not in UNIT_KINDS]


def _closed_one_piece(mesh: trimesh.Trimesh) -> bool:
    """The cheap part of :func:`_problems` (trimesh's cached edge checks), for the
    intermediate decimation passes."""
    return bool(mesh.is_watertight and mesh.is_winding_consistent
                and len(trimesh.graph.connected_components(mesh.face_adjacency,
                                                           nodes=np.arange(len(mesh.faces)),
                                                           min_len=1)) == 1)


def smooth_and_decimate(mesh: trimesh.Trimesh, max_faces: int = MAX_FACES,
                        smoothing_iterations: int = 10) -> tuple[trimesh.Trimesh, list[str]]:
    """HC-Laplacian smoothing (``trimesh.smoothing.filter_humphrey``, alpha 0.1,
    beta 0.5), then decimation to at most ``max_faces`` triangles in halving
    passes (fast-simplification on float64 vertices, the largest piece kept after
    each pass), with the first aggressiveness (7, 5, 3) whose every pass leaves a
    sound surface (:func:`check_mesh`); the smoothed mesh itself when none does.
    Returns the mesh and its remaining problems (empty when sound; check_mesh's
    units line left out). The input is not modified.

    HC-Laplacian rather than Taubin: on LIDC masks (branches one voxel wide)
    10 Taubin iterations (lambda 0.5, mu -0.53) shrank the lumen by 6 % and
    pinched 11 thin branches shut; HC-Laplacian shrank it by 0.2 % and pinched
    2, with a surface almost as smooth (95th percentile of the dihedral angles 27
    against 22 degrees; 44 unsmoothed).
    """
    import fast_simplification

    m = mesh.copy()
    if smoothing_iterations > 0:
        trimesh.smoothing.filter_humphrey(m, alpha=0.1, beta=0.5,
                                          iterations=smoothing_iterations)
    m = _outward(m)
    if len(m.faces) <= max_faces:
        return m, _problems(m)
    for agg in (7, 5, 3):
        cur = m
        while len(cur.faces) > max_faces:
            v, f = fast_simplification.simplify(
                np.asarray(cur.vertices, dtype=np.float64), np.asarray(cur.faces, dtype=np.int32),
                target_count=max(max_faces, len(cur.faces) // 2), agg=agg)
            nxt = _outward(_largest_piece(trimesh.Trimesh(v, f, process=True)))
            if (not _closed_one_piece(nxt)
                    or len(nxt.faces) > max(max_faces, 0.99 * len(cur.faces))):
                break
            cur = nxt
        if len(cur.faces) <= max_faces and not _problems(cur):
            return cur, []
    return m, _problems(m)


def mesh_from_volume(vol: AirwayVolume, max_faces: int = MAX_FACES,
                     smoothing_iterations: int = 10, blur: float = 0.5) -> trimesh.Trimesh:
    """The closed lumen surface of ``vol`` in its world frame (mm), outward
    normals, at most ``max_faces`` triangles (see the module docstring).

    Raises:
        InvalidAirwayMap: an empty mask, or a surface that fails
            :func:`check_mesh` (the message lists why).
    """
    from skimage.measure import marching_cubes

    if not vol.mask.any():
        raise InvalidAirwayMap(f"{vol.source or 'volume'}: the mask has no lumen voxel")
    pad = 2
    field = np.pad(vol.mask, pad).astype(np.float32)
    if blur > 0:
        field = ndimage.gaussian_filter(field, sigma=blur, mode="constant")
    verts, faces, _, _ = marching_cubes(field, level=0.5, allow_degenerate=False)
    verts = vol.to_world(verts - pad)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    mesh = _outward(_largest_piece(mesh))
    mesh, problems = smooth_and_decimate(mesh, max_faces, smoothing_iterations)
    if problems:
        raise InvalidAirwayMap([f"surface from {vol.source or 'volume'}: {p}" for p in problems])
    return trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False)
