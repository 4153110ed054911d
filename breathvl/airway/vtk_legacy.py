"""Legacy VTK ``POLYDATA`` surfaces (3D Slicer's default ``.vtk`` export).

meshio 5.3 reads legacy VTK only as UNSTRUCTURED_GRID and the structured types, so
``breathvl.airway.io.read_mesh`` cannot open a Slicer surface. This module reads the
POINTS and POLYGONS / TRIANGLE_STRIPS of a POLYDATA file (ASCII or BINARY, file
versions 2-4 and 5.1 with OFFSETS / CONNECTIVITY) and hands everything else to
``read_mesh``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray

from breathvl.errors import InvalidAirwayMap

_DTYPES = {"float": ">f4", "double": ">f8", "int": ">i4", "unsigned_int": ">u4",
           "long": ">i8", "unsigned_long": ">u8", "vtktypeint64": ">i8", "vtktypeint32": ">i4",
           "short": ">i2", "unsigned_short": ">u2", "char": ">i1", "unsigned_char": ">u1"}


def is_vtk_polydata(path: str | Path) -> bool:
    """True for a legacy ``.vtk`` file whose dataset is POLYDATA."""
    p = Path(path)
    if p.suffix.lower() != ".vtk" or not p.is_file():
        return False
    with p.open("rb") as f:
        head = f.read(1024)
    return b"DATASET POLYDATA" in head.upper()


def read_surface(path: str | Path) -> trimesh.Trimesh:
    """Read a surface mesh, mm: legacy VTK POLYDATA here, anything else through
    :func:`breathvl.airway.io.read_mesh`. Like ``read_mesh``, merges duplicate
    vertices and repairs nothing.

    Raises:
        InvalidAirwayMap: a missing, corrupt or empty file.
    """
    if not is_vtk_polydata(path):
        from breathvl.airway.io import read_mesh

        return read_mesh(path)
    vertices, faces = read_vtk_polydata(path)
    if len(faces) == 0:
        raise InvalidAirwayMap(f"{path}: mesh has no triangles")
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.merge_vertices()
    return mesh


class _Cursor:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    def line(self) -> str | None:
        while self.pos < len(self.data):
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            text = self.data[self.pos:end].decode("latin-1").strip()
            self.pos = end + 1
            if text:
                return text
        return None

    def binary(self, count: int, dtype: str) -> NDArray[np.generic]:
        size = np.dtype(dtype).itemsize * count
        if self.pos + size > len(self.data):
            raise ValueError("file ends inside a binary array")
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def ascii(self, count: int) -> NDArray[np.float64]:
        vals: list[str] = []
        while len(vals) < count:
            text = self.line()
            if text is None:
                raise ValueError("file ends inside an ASCII array")
            vals.extend(text.split())
        return np.asarray(vals[:count], dtype=np.float64)


def read_vtk_polydata(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a legacy POLYDATA file.

    Polygons with more than three corners are fan-triangulated, triangle strips are
    split into triangles; VERTICES and LINES cells are ignored.

    Raises:
        InvalidAirwayMap: a file that is not a readable legacy POLYDATA surface.
    """
    p = Path(path)
    try:
        return _read(p.read_bytes())
    except InvalidAirwayMap:
        raise
    except Exception as e:  # corrupt files raise anything from the parsing
        raise InvalidAirwayMap(f"{p}: cannot read VTK POLYDATA: {e}") from None


def _read_cells(cur: _Cursor, binary: bool, n: int, size: int
                ) -> list[NDArray[np.int64]]:
    """One cell array as a list of vertex-index arrays."""
    save = cur.pos
    nxt = cur.line()
    if nxt is not None and nxt.upper().startswith("OFFSETS"):  # file version 5.1
        dt = _DTYPES[nxt.split()[1].lower()]
        offsets = (cur.binary(n, dt) if binary else cur.ascii(n)).astype(np.int64)
        hdr = cur.line() or ""
        if not hdr.upper().startswith("CONNECTIVITY"):
            raise ValueError("OFFSETS without CONNECTIVITY")
        dt = _DTYPES[hdr.split()[1].lower()]
        conn = (cur.binary(size, dt) if binary else cur.ascii(size)).astype(np.int64)
        return [conn[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]
    cur.pos = save
    flat = (cur.binary(size, ">i4") if binary else cur.ascii(size)).astype(np.int64)
    cells: list[NDArray[np.int64]] = []
    if size == 4 * n and np.all(flat[::4] == 3):  # all triangles: fast path
        return [flat.reshape(n, 4)[:, 1:]]
    i = 0
    for _ in range(n):
        k = int(flat[i])
        cells.append(flat[i + 1:i + 1 + k])
        i += k + 1
    return cells


def _read(data: bytes) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    cur = _Cursor(data)
    first = cur.line() or ""
    if not first.lower().startswith("# vtk datafile"):
        raise ValueError("not a legacy VTK file (no '# vtk DataFile' header)")
    cur.line()  # title
    fmt = (cur.line() or "").upper()
    if fmt not in ("ASCII", "BINARY"):
        raise ValueError(f"expected ASCII or BINARY, got {fmt!r}")
    binary = fmt == "BINARY"
    points: NDArray[np.float64] | None = None
    tris: list[NDArray[np.int64]] = []
    while (text := cur.line()) is not None:
        words = text.split()
        key = words[0].upper()
        if key == "DATASET":
            if words[1].upper() != "POLYDATA":
                raise ValueError(f"dataset is {words[1]}, not POLYDATA")
        elif key == "POINTS":
            n = int(words[1])
            dt = _DTYPES[words[2].lower()]
            raw = cur.binary(3 * n, dt) if binary else cur.ascii(3 * n)
            points = np.asarray(raw, dtype=np.float64).reshape(n, 3)
        elif key in ("POLYGONS", "TRIANGLE_STRIPS", "VERTICES", "LINES"):
            cells = _read_cells(cur, binary, int(words[1]), int(words[2]))
            if key == "POLYGONS":
                for c in cells:
                    c2 = np.atleast_2d(c)
                    if c2.shape[1] == 3:
                        tris.append(c2)
                    elif c2.shape[1] > 3:  # fan
                        k = c2.shape[1]
                        tris.append(np.stack([np.repeat(c2[:, :1], k - 2, axis=1).ravel(),
                                              c2[:, 1:-1].ravel(), c2[:, 2:].ravel()], axis=1))
            elif key == "TRIANGLE_STRIPS":
                for c in cells:
                    for i in range(len(c) - 2):
                        a, b, d = c[i], c[i + 1], c[i + 2]
                        tris.append(np.array([[a, b, d] if i % 2 == 0 else [b, a, d]]))
        elif key in ("POINT_DATA", "CELL_DATA", "METADATA", "FIELD"):
            break  # attributes follow; the geometry is complete
    if points is None:
        raise ValueError("no POINTS section")
    faces = np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
        raise ValueError(f"triangle index out of range (0..{len(points) - 1})")
    return points, faces
