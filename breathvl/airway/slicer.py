"""An airway map as files 3D Slicer loads in its RAS scene, in the frame of the
scope transforms the client sends over OpenIGTLink (``breathvl map export --slicer``).

- ``airway.stl``: the lumen surface, binary STL in RAS (mm), its header saying
  ``SPACE=RAS`` (how Slicer tells a mesh's patient frame; a mesh without it is read as
  LPS since Slicer 4.11);
- ``centerline/<branch>.mrk.json``: one markups curve per branch (Slicer's markups
  JSON, ``coordinateSystem`` RAS, ``coordinateUnits`` mm), its control points the
  branch's centerline from its start at the parent to its end;
- ``slicer.json``: what was written, from which orientation, and how to load it.

A map in LPS is flipped to RAS (x and y negated, :func:`breathvl.geometry.to_ras`),
the same conversion the OpenIGTLink transforms get, so that the scope moves inside
the model; a map whose orientation is unknown is refused (ValueError).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from breathvl.airway.map import AirwayMap
from breathvl.geometry import points_to_ras

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                  "Markups/Resources/Schema/markups-schema-v1.0.3.json#")
STL_HEADER = b"BREATH-VL airway lumen surface, mm. SPACE=RAS"
MAX_CURVE_POINTS = 200
"""Control points per branch curve at most (a branch's polyline is subsampled evenly
beyond it: Slicer interpolates between control points)."""


def _file_name(branch: str) -> str:
    """A branch name as a file name (letters, digits, ``-``, ``_``, ``.``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", branch) or "branch"


def write_stl_ras(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary STL of a triangle mesh whose (V, 3) ``vertices`` are RAS mm, with the
    ``SPACE=RAS`` header and per-face normals."""
    tri = vertices[faces]  # (F, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-30), 0.0)
    record = np.zeros(len(faces), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                         ("attr", "<u2")])
    record["n"] = normals
    record["v"] = tri
    with path.open("wb") as f:
        f.write(STL_HEADER.ljust(80, b" "))
        f.write(np.uint32(len(faces)).tobytes())
        f.write(record.tobytes())


def curve_markups(name: str, points_ras: np.ndarray) -> dict[str, Any]:
    """Slicer's markups JSON for one open curve through ``points_ras`` ((N, 3) mm)."""
    n = len(points_ras)
    if n > MAX_CURVE_POINTS:
        keep = np.unique(np.round(np.linspace(0, n - 1, MAX_CURVE_POINTS)).astype(int))
        points_ras = points_ras[keep]
    return {"@schema": MARKUPS_SCHEMA, "markups": [{
        "type": "Curve", "coordinateSystem": "RAS", "coordinateUnits": "mm", "name": name,
        "locked": True, "labelFormat": "%N-%d",
        "controlPoints": [{"id": str(i + 1), "label": f"{name}-{i + 1}",
                           "position": [float(c) for c in p], "positionStatus": "defined"}
                          for i, p in enumerate(points_ras)],
        "display": {"visibility": True, "pointLabelsVisibility": False}}]}


def export_slicer(amap: AirwayMap, out: str | Path) -> dict[str, Any]:
    """Write the map as Slicer files into ``out`` (see the module docstring); returns
    the ``slicer.json`` record. Raises ValueError when the map's orientation is not
    RAS or LPS."""
    orientation = amap.tree.orientation
    out = Path(out)
    vertices = points_to_ras(np.asarray(amap.mesh.vertices), orientation)  # ValueError first
    faces = np.asarray(amap.mesh.faces, dtype=np.int64)
    out.mkdir(parents=True, exist_ok=True)
    write_stl_ras(out / "airway.stl", vertices, faces)
    curves = out / "centerline"
    curves.mkdir(exist_ok=True)
    written: dict[str, str] = {}
    for b in amap.tree:
        fname = f"{_file_name(b.name)}.mrk.json"
        if fname in written.values():
            fname = f"{_file_name(b.name)}-{len(written)}.mrk.json"
        doc = curve_markups(b.name, points_to_ras(b.points, orientation))
        (curves / fname).write_text(json.dumps(doc, indent=1) + "\n")
        written[b.name] = f"centerline/{fname}"
    record = {"from_orientation": orientation, "coordinate_system": "RAS", "units": "mm",
              "model": "airway.stl", "triangles": int(len(faces)), "curves": written,
              "igtl": {"transform": "Scope (camera-to-RAS, mm, OpenCV camera: y down, "
                                    "looking along +z)",
                       "camera": "ScopeCamera (the same pose as SlicerIGT's Viewpoint "
                                 "wants it: y up, looking along -z)",
                       "string": "Branch (branch, insertion depth, tracking state)",
                       "port": 18944},
              "how_to_load": "Slicer: drag airway.stl and centerline/*.mrk.json into the "
                             "window (or File > Add Data); OpenIGTLinkIF listens on 18944; "
                             "put a model under the 'Scope' transform to see the scope "
                             "move; drive Viewpoint with 'ScopeCamera' to see what it sees"}
    (out / "slicer.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
