"""The map checks and the mesh repair of :mod:`breathvl.airway.validation`, on
files: what ``breathvl map check`` and ``breathvl map repair`` run.
"""

from __future__ import annotations

from pathlib import Path

from breathvl.airway.io import read_centerline, read_mesh, write_mesh
from breathvl.airway.map import AirwayMap
from breathvl.airway.validation import check_mesh, repair_mesh, validate_map
from breathvl.errors import InvalidAirwayMap


def check_map_files(mesh_path: str | Path, centerline_path: str | Path) -> list[str]:
    """Every problem of a mesh file and its ``centerline.json`` (reading errors
    included, one line each); empty when the map is fine."""
    problems: list[str] = []
    mesh = tree = None
    try:
        mesh = read_mesh(mesh_path)
    except InvalidAirwayMap as e:
        problems += e.problems
    try:
        tree = read_centerline(centerline_path)
    except InvalidAirwayMap as e:
        problems += e.problems
    if mesh is None:
        return problems
    if tree is None:
        return problems + check_mesh(mesh)
    amap = AirwayMap(mesh, tree, {"mesh": str(mesh_path), "centerline": str(centerline_path)})
    try:
        validate_map(amap)
    except InvalidAirwayMap as e:
        problems += e.problems
    return problems


def repair_mesh_file(mesh_path: str | Path, out_path: str | Path, scale: float = 1.0
                     ) -> list[str]:
    """Repair a mesh file into ``out_path``; returns lines saying what was fixed
    and what is left.

    Raises:
        InvalidAirwayMap: an unreadable input.
    """
    mesh = read_mesh(mesh_path)
    before = check_mesh(mesh)
    repaired = repair_mesh(mesh, scale=scale)
    after = check_mesh(repaired)
    write_mesh(out_path, repaired)
    lines = [f"fixed: {p}" for p in before if p not in after]
    if scale != 1.0:
        lines.append(f"scaled by {scale:g}")
    lines += [f"still: {p}" for p in after]
    lines.append(f"{len(mesh.faces)} -> {len(repaired.faces)} faces, "
                 f"volume {float(repaired.volume):.1f} mm^3 -> {out_path}")
    return lines
