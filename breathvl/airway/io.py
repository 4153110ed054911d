"""Reading and writing airway maps.

Meshes: STL, PLY, OBJ (trimesh); legacy VTK POLYDATA and VTK XML PolyData (.vtp) by
breathvl.airway.vtk_formats; legacy UNSTRUCTURED_GRID .vtk and .vtu (meshio).

A case folder's map (:class:`breathvl.io.case.Case`) is read by :func:`load_case_map`.

``centerline.json`` schema (version 1; extra keys are allowed and kept out of the
library's way)::

    {
      "version": 1,
      "units": "mm",
      "orientation": "RAS" | "LPS" | null,
      "branches": [
        {"name": "Trachea", "parent": null, "children": ["RMB", "LMB"],
         "generation": 0,
         "points": [[x, y, z], ...],      # mm, CT frame, proximal -> distal, N >= 2
         "radii": [r, ...],               # mm, one per point
         "landmark": [x, y, z] | null}    # mm, see breathvl.airway.landmarks
      ]
    }

A whole map serializes to one compact binary blob (``map_to_blob``), a
compressed ``.npz`` holding the float64 vertices, the int32 faces and the tree JSON;
it round-trips losslessly.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.airway.validation import validate_map
from breathvl.airway.vtk_formats.legacy import (
    is_vtk_polydata,
    read_vtk_polydata,
    write_vtk_polydata,
)
from breathvl.airway.vtk_formats.vtp import read_vtp, write_vtp
from breathvl.errors import InvalidAirwayMap
from breathvl.io.case import Case
from breathvl.io.text import read_utf8

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".vtk", ".vtp", ".vtu", ".off", ".glb")
BLOB_MAGIC = b"BVLMAP1\n"
MAX_BLOB_UNPACKED_BYTES = 1 << 30
"""The most a map blob may unpack to (1 GiB; a 130k-triangle airway unpacks to about
5 MB): a blob that claims more is refused before anything is decompressed."""
BLOB_MEMBERS = ("vertices.npy", "faces.npy", "tree.npy", "meta.npy")


class BranchModel(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str = Field(min_length=1)
    parent: str | None
    children: list[str]
    generation: int = Field(ge=0)
    points: list[tuple[float, float, float]] = Field(min_length=2)
    radii: list[float]
    landmark: tuple[float, float, float] | None = None


class CenterlineModel(BaseModel):
    model_config = ConfigDict(extra="allow")
    version: int
    units: str
    orientation: str | None = None
    branches: list[BranchModel] = Field(min_length=1)


def tree_to_dict(tree: CenterlineTree) -> dict[str, Any]:
    """The ``centerline.json`` document of a tree (full float64 precision)."""
    return {
        "version": 1,
        "units": tree.units,
        "orientation": tree.orientation,
        "branches": [
            {"name": b.name, "parent": b.parent, "children": list(b.children),
             "generation": b.generation, "points": b.points.tolist(),
             "radii": b.radii.tolist(),
             "landmark": None if b.landmark is None else b.landmark.tolist()}
            for b in tree
        ],
    }


def tree_from_dict(doc: dict[str, Any], source: str = "centerline") -> CenterlineTree:
    """Parse and validate a ``centerline.json`` document.

    Raises:
        InvalidAirwayMap: schema errors (naming the field) and tree errors.
    """
    try:
        model = CenterlineModel.model_validate(doc)
    except ValidationError as e:
        problems = [f"{source}: {'.'.join(str(v) for v in err['loc'])}: {err['msg']}"
                    for err in e.errors()[:10]]
        raise InvalidAirwayMap(problems) from None
    if model.version != 1:
        raise InvalidAirwayMap(f"{source}: unsupported centerline version {model.version} "
                               "(this library reads version 1)")
    branches = [Branch(name=b.name, parent=b.parent, children=tuple(b.children),
                       generation=b.generation, points=np.asarray(b.points),
                       radii=np.asarray(b.radii),
                       landmark=None if b.landmark is None else np.asarray(b.landmark))
                for b in model.branches]
    return CenterlineTree(branches, orientation=model.orientation, units=model.units)


def read_centerline(path: str | Path) -> CenterlineTree:
    p = Path(path)
    if not p.is_file():
        raise InvalidAirwayMap(f"centerline file {p} does not exist")
    try:
        doc = json.loads(read_utf8(p, InvalidAirwayMap))
    except json.JSONDecodeError as e:
        raise InvalidAirwayMap(f"{p} is not valid JSON: {e}") from None
    return tree_from_dict(doc, source=str(p))


def write_centerline(path: str | Path, tree: CenterlineTree) -> None:
    Path(path).write_text(json.dumps(tree_to_dict(tree)))


def read_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a triangle surface, mm, without repairing or reorienting anything.

    Legacy ``.vtk`` POLYDATA and ``.vtp`` go through
    :mod:`breathvl.airway.vtk_formats`; legacy UNSTRUCTURED_GRID ``.vtk`` and ``.vtu``
    (triangle cells) through meshio; everything else through trimesh.

    Raises:
        InvalidAirwayMap: a missing file, an unknown suffix, a corrupt file (naming
            it and the problem), no triangles.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidAirwayMap(f"mesh file {p} does not exist")
    suffix = p.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InvalidAirwayMap(f"{p}: unsupported mesh format {suffix!r}; "
                               f"use one of {', '.join(MESH_SUFFIXES)}")
    try:
        if suffix == ".vtp" or is_vtk_polydata(p):
            reader = read_vtp if suffix == ".vtp" else read_vtk_polydata
            vertices, faces = reader(p)
            mesh = trimesh.Trimesh(vertices, faces, process=False)
        elif suffix in (".vtk", ".vtu"):
            import meshio

            m = meshio.read(str(p))
            tris = [c.data for c in m.cells if c.type == "triangle"]
            if not tris:
                raise InvalidAirwayMap(f"{p}: no triangle cells (found "
                                       f"{', '.join(c.type for c in m.cells) or 'none'})")
            mesh = trimesh.Trimesh(np.asarray(m.points, dtype=np.float64)[:, :3],
                                   np.concatenate(tris), process=False)
        else:
            loaded = trimesh.load(str(p), force="mesh", process=False)
            if not isinstance(loaded, trimesh.Trimesh):
                raise InvalidAirwayMap(f"{p}: no triangle mesh found")
            mesh = loaded
    except InvalidAirwayMap:
        raise
    except Exception as e:  # parsers raise anything on corrupt files
        raise InvalidAirwayMap(f"{p}: cannot read mesh: {e}") from None
    if len(mesh.faces) == 0:
        raise InvalidAirwayMap(f"{p}: mesh has no triangles")
    # merge duplicate vertices (STL and VTK store them per face); topology only
    mesh.merge_vertices()
    return mesh


def write_mesh(path: str | Path, mesh: trimesh.Trimesh) -> None:
    """Write a mesh; the format follows the suffix (binary PLY recommended).

    ``.vtk`` is legacy binary POLYDATA and ``.vtp`` zlib-compressed XML PolyData
    (:mod:`breathvl.airway.vtk_formats`, float64 points), ``.vtu`` goes through meshio,
    everything else through trimesh.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".vtk":
        write_vtk_polydata(p, mesh.vertices, mesh.faces)
    elif suffix == ".vtp":
        write_vtp(p, mesh.vertices, mesh.faces)
    elif suffix == ".vtu":
        import meshio

        meshio.write(str(p), meshio.Mesh(np.asarray(mesh.vertices, dtype=np.float64),
                                         [("triangle", np.asarray(mesh.faces))]))
    else:
        mesh.export(str(p))


def load_map(mesh_path: str | Path, centerline_path: str | Path, validate: bool = True,
             meta: dict[str, Any] | None = None) -> AirwayMap:
    """Read a mesh and its centerline tree into an AirwayMap.

    With ``validate`` (the default) the map is checked by
    :func:`breathvl.airway.validation.validate_map`, which raises InvalidAirwayMap
    listing every problem (and offering a repaired mesh where one exists).
    """
    mesh = read_mesh(mesh_path)
    tree = read_centerline(centerline_path)
    amap = AirwayMap(mesh, tree, dict(meta or {}, mesh=str(mesh_path),
                                       centerline=str(centerline_path)))
    if validate:
        validate_map(amap)
    return amap


def load_case_map(case: Case, validate: bool = False) -> AirwayMap:
    """The AirwayMap of a case folder (``airway.ply`` + ``centerline.json``), not
    validated unless ``validate`` (see :func:`load_map`)."""
    return load_map(case.path / "airway.ply", case.path / "centerline.json",
                    validate=validate)


def save_map(directory: str | Path, amap: AirwayMap) -> None:
    """Write ``airway.ply`` and ``centerline.json`` into ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    write_mesh(d / "airway.ply", amap.mesh)
    write_centerline(d / "centerline.json", amap.tree)


def map_to_blob(amap: AirwayMap) -> bytes:
    """Serialize a map to one compact, lossless binary blob."""
    buf = io.BytesIO()
    tree_json = json.dumps(tree_to_dict(amap.tree)).encode()
    meta_json = json.dumps(amap.meta, default=str).encode()
    np.savez_compressed(buf, vertices=np.asarray(amap.mesh.vertices, dtype=np.float64),
                        faces=np.asarray(amap.mesh.faces, dtype=np.int32),
                        tree=np.frombuffer(tree_json, dtype=np.uint8),
                        meta=np.frombuffer(meta_json, dtype=np.uint8))
    return BLOB_MAGIC + buf.getvalue()


def _check_blob_members(payload: bytes, max_unpacked: int) -> None:
    """Refuse a blob whose archive is not the four members of :func:`map_to_blob`, or
    whose members declare more than ``max_unpacked`` bytes in all (a zip bomb)."""
    try:
        with zipfile.ZipFile(io.BytesIO(payload)) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as e:
        raise InvalidAirwayMap(f"corrupt airway map blob: {e}") from None
    names = sorted(i.filename for i in infos)
    if names != sorted(BLOB_MEMBERS):
        raise InvalidAirwayMap(f"corrupt airway map blob: members {names}, expected "
                               f"{sorted(BLOB_MEMBERS)}")
    unpacked = sum(i.file_size for i in infos)
    if unpacked > max_unpacked:
        raise InvalidAirwayMap(f"airway map blob unpacks to {unpacked} bytes, more than the "
                               f"{max_unpacked} allowed")


def map_from_blob(blob: bytes, max_unpacked: int = MAX_BLOB_UNPACKED_BYTES) -> AirwayMap:
    """Inverse of :func:`map_to_blob`. Raises InvalidAirwayMap on a foreign or corrupt
    blob, or one that would unpack to more than ``max_unpacked`` bytes."""
    if not blob.startswith(BLOB_MAGIC):
        raise InvalidAirwayMap("not an airway map blob (bad magic header)")
    _check_blob_members(blob[len(BLOB_MAGIC):], max_unpacked)
    try:
        with np.load(io.BytesIO(blob[len(BLOB_MAGIC):]), allow_pickle=False) as z:
            vertices, faces = z["vertices"], z["faces"]
            doc = json.loads(z["tree"].tobytes())
            meta = json.loads(z["meta"].tobytes())
    except Exception as e:
        raise InvalidAirwayMap(f"corrupt airway map blob: {e}") from None
    mesh = trimesh.Trimesh(vertices, faces.astype(np.int64), process=False)
    return AirwayMap(mesh, tree_from_dict(doc, source="blob"), meta)
