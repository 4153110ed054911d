"""From a patient's mesh or segmentation to a sound mesh and an unnamed tree.

:func:`build_from_volume` is the common path: clean the mask
(:func:`~breathvl.airway.build.volume.clean_mask`), build the centerline tree
(:func:`~breathvl.airway.build.skeleton.centerline_tree`) and run the sanity
checks on it (:mod:`breathvl.airway.build.checks`: units, a tree, the lobar
level) before the slower meshing
(:func:`~breathvl.airway.build.surface.mesh_from_volume`), rebuild the tree cut
back into that surface (same skeleton) and check it again, validate the map
(:func:`breathvl.airway.validation.validate_map`) and compute the landmarks.
:func:`build_from_mesh` voxelizes a surface first; :func:`build_from_segmentation`
reads a mask file first. Each returns the mesh, the tree (hierarchical names ``B``,
``B.1``, ...; naming is a later step) and a JSON-ready report.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from breathvl.airway.build.checks import check_tree, trachea_width, tree_extent
from breathvl.airway.build.skeleton import (
    BackgroundDistance,
    SkeletonSettings,
    centerline_tree,
    skeleton_voxels,
)
from breathvl.airway.build.surface import MAX_FACES, mesh_from_volume
from breathvl.airway.build.volume import (
    AirwayVolume,
    clean_mask,
    load_segmentation,
    voxelize_mesh,
)
from breathvl.airway.landmarks import compute_landmarks
from breathvl.airway.map import AirwayMap
from breathvl.airway.raycast import RayCaster
from breathvl.airway.tree import CenterlineTree
from breathvl.airway.validation import (
    OPEN_SURFACE_KINDS,
    UNIT_KINDS,
    find_mesh_problems,
    repair_mesh,
    validate_map,
)
from breathvl.errors import InvalidAirwayMap


def _tree_summary(tree: CenterlineTree) -> dict[str, Any]:
    return {"branches": len(tree),
            "generations": int(max(b.generation for b in tree)),
            "leaves": sum(1 for b in tree if not b.children),
            "trachea_width": trachea_width(tree),
            "extent": tree_extent(tree),
            "orientation": tree.orientation}


def build_from_volume(vol: AirwayVolume, closing_radius: int = 1,
                      max_faces: int = MAX_FACES, settings: SkeletonSettings | None = None,
                      mesh: trimesh.Trimesh | None = None
                      ) -> tuple[trimesh.Trimesh, CenterlineTree, dict[str, Any]]:
    """Mesh, unnamed tree with landmarks, and report of an airway volume.

    Args:
        vol: the lumen mask and its affine (mm).
        closing_radius: binary closing of :func:`clean_mask`, voxels (0 for an
            exact mask such as a voxelized closed surface).
        max_faces: triangle budget of the surface.
        settings: skeleton parameters.
        mesh: a sound surface to use instead of meshing the volume (the caller's
            own, in the volume's world frame).

    Raises:
        InvalidAirwayMap: an empty mask, no tree-like component, units that are not
            mm (with the ``--scale`` to use), fewer branches than the lobar level,
            a map that does not validate.
    """
    report: dict[str, Any] = {"source": vol.source, "orientation": vol.orientation,
                              "seconds": {}}
    secs = report["seconds"]
    t = time.perf_counter()
    clean, clean_rep = clean_mask(vol, closing_radius=closing_radius)
    secs["clean"] = time.perf_counter() - t
    report["clean"] = clean_rep.as_dict()
    report["grid"] = {"shape": list(clean.mask.shape),
                      "spacing": [float(s) for s in clean.spacing],
                      "axcodes": list(vol.axcodes) if vol.axcodes else None}
    # the tree first, checked before the (slower) surface: a map in the wrong units
    # fails in seconds; then again, cut back into the surface
    t = time.perf_counter()
    skeleton, distance = skeleton_voxels(clean), BackgroundDistance(clean)
    first, _ = centerline_tree(clean, settings, skeleton=skeleton, distance=distance)
    report["tree"] = _tree_summary(first)
    report["warnings"] = check_tree(first)
    secs["centerline"] = time.perf_counter() - t
    t = time.perf_counter()
    if mesh is None:
        mesh = mesh_from_volume(clean, max_faces=max_faces)
    secs["surface"] = time.perf_counter() - t
    report["mesh"] = {"faces": len(mesh.faces), "volume_mm3": float(mesh.volume)}
    t = time.perf_counter()
    tree, skel_rep = centerline_tree(clean, settings, inside=RayCaster(mesh).contains,
                                     skeleton=skeleton, distance=distance)
    secs["centerline"] += time.perf_counter() - t
    report["skeleton"] = skel_rep.as_dict()
    report["tree"] = _tree_summary(tree)
    report["warnings"] = check_tree(tree)
    t = time.perf_counter()
    amap = AirwayMap(mesh, tree, {"source": vol.source})
    validate_map(amap)
    tree = compute_landmarks(amap)
    secs["landmarks"] = time.perf_counter() - t
    secs["total"] = float(sum(secs.values()))
    return mesh, tree, report


def build_from_mesh(mesh: trimesh.Trimesh, scale: float = 1.0, orientation: str | None = None,
                    spacing: float | None = None, max_faces: int = MAX_FACES,
                    remesh: bool = True, settings: SkeletonSettings | None = None
                    ) -> tuple[trimesh.Trimesh, CenterlineTree, dict[str, Any]]:
    """Mesh, unnamed tree and report from an airway surface.

    Args:
        mesh: closed airway lumen surface (not modified).
        scale: factor applied to the vertices first (to mm).
        orientation: the mesh's frame (``"RAS"``, ``"LPS"``) when known, else None.
        spacing: voxel size, mm after scaling (default: fit to the thinnest
            branches, :func:`~breathvl.airway.build.volume.auto_spacing`).
        max_faces: triangle budget of the rebuilt surface.
        remesh: return the surface rebuilt from the voxels (smoothed, decimated); with
            False, the input surface itself (scaled, repaired where needed).

    A surface with open edges, non-manifold edges or inconsistent winding is first
    repaired (:func:`breathvl.airway.validation.repair_mesh`); the report says so.

    Raises:
        InvalidAirwayMap: a surface the repair cannot close, and everything
            :func:`build_from_volume` raises.
    """
    t = time.perf_counter()
    if not np.isfinite(scale) or scale <= 0:
        raise InvalidAirwayMap(f"--scale must be a positive number, got {scale}")
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64) * scale,
                        np.asarray(mesh.faces), process=False)
    # a parity voxelization needs a closed surface, nothing more (trimesh's cached
    # edge checks; find_mesh_problems itself is slow on large meshes)
    repaired: list[str] = []
    if not (m.is_watertight and m.is_winding_consistent):
        before = [p.message for p in find_mesh_problems(m)
                  if p.kind not in UNIT_KINDS]  # units: see checks
        m = repair_mesh(m)
        # problems of an input surface that stop a parity voxelization
        after = [p.message for p in find_mesh_problems(m) if p.kind in OPEN_SURFACE_KINDS]
        if after:
            raise InvalidAirwayMap([f"input surface: {p}" for p in after]
                                   + ["the surface must be closed to find its inside; "
                                      "`breathvl map repair` could not close it"])
        repaired = before
    t_repair = time.perf_counter() - t
    t = time.perf_counter()
    vol = voxelize_mesh(m, spacing, orientation=orientation)
    t_vox = time.perf_counter() - t
    out_mesh, tree, report = build_from_volume(vol, closing_radius=0, max_faces=max_faces,
                                               settings=settings,
                                               mesh=None if remesh else m)
    report["input"] = {"faces": len(mesh.faces), "scale": scale, "repaired": repaired,
                       "voxel_size": float(vol.spacing[0])}
    report["seconds"]["repair"] = t_repair
    report["seconds"]["voxelize"] = t_vox
    report["seconds"]["total"] += t_repair + t_vox
    return out_mesh, tree, report


def build_from_segmentation(path: str | Path,
                            spacing: float | tuple[float, float, float] | None = None,
                            frame: str = "RAS", orientation: str | None = None,
                            scale: float = 1.0, closing_radius: int = 1,
                            max_faces: int = MAX_FACES,
                            settings: SkeletonSettings | None = None
                            ) -> tuple[trimesh.Trimesh, CenterlineTree, dict[str, Any]]:
    """Mesh, unnamed tree and report from a mask file (see
    :func:`~breathvl.airway.build.volume.load_segmentation` for ``spacing``,
    ``frame`` and ``orientation``); ``scale`` multiplies the affine (to mm).

    Raises:
        InvalidAirwayMap: an unreadable file, and everything
            :func:`build_from_volume` raises.
    """
    t = time.perf_counter()
    vol = load_segmentation(path, spacing=spacing, frame=frame, orientation=orientation)
    if scale != 1.0:
        if not np.isfinite(scale) or scale <= 0:
            raise InvalidAirwayMap(f"--scale must be a positive number, got {scale}")
        affine = vol.affine.copy()
        affine[:3, :] *= scale
        vol = AirwayVolume(vol.mask, affine, vol.orientation, vol.source, vol.axcodes)
    t_read = time.perf_counter() - t
    out_mesh, tree, report = build_from_volume(vol, closing_radius=closing_radius,
                                               max_faces=max_faces, settings=settings)
    report["input"] = {"shape": list(vol.mask.shape), "scale": scale,
                       "voxels": int(report["clean"]["voxels_in"])}
    report["seconds"]["read"] = t_read
    report["seconds"]["total"] += t_read
    return out_mesh, tree, report
