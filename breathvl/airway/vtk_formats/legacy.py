"""Legacy VTK ``.vtk`` POLYDATA surfaces (3D Slicer's default export), read and written.

POINTS and POLYGONS / TRIANGLE_STRIPS, ASCII or BINARY (big-endian), file versions
2-4 and 5.1 (OFFSETS / CONNECTIVITY); dataset FIELD data and METADATA blocks are
skipped, VERTICES and LINES ignored, POINT_DATA / CELL_DATA end the read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.vtk_formats.cells import (
    Surface,
    as_surface,
    check_indices,
    parse_file,
    triangulate,
)
from breathvl.errors import InvalidAirwayMap

_DTYPES = {"float": ">f4", "double": ">f8", "int": ">i4", "unsigned_int": ">u4",
           "long": ">i8", "unsigned_long": ">u8", "vtktypeint64": ">i8", "vtktypeint32": ">i4",
           "vtkidtype": ">i8", "short": ">i2", "unsigned_short": ">u2", "char": ">i1",
           "unsigned_char": ">u1", "bit": ">u1"}


def is_vtk_polydata(path: str | Path) -> bool:
    """True for a legacy ``.vtk`` file whose dataset is POLYDATA."""
    p = Path(path)
    if p.suffix.lower() != ".vtk" or not p.is_file():
        return False
    with p.open("rb") as f:
        head = f.read(1024)
    return b"DATASET POLYDATA" in head.upper()


class _Cursor:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    def raw_line(self) -> str | None:
        if self.pos >= len(self.data):
            return None
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        text = self.data[self.pos:end].decode("latin-1").strip()
        self.pos = end + 1
        return text

    def line(self) -> str | None:
        while (text := self.raw_line()) is not None:
            if text:
                return text
        return None

    def binary(self, count: int, dtype: str) -> NDArray[np.generic]:
        size = np.dtype(dtype).itemsize * count
        if self.pos + size > len(self.data):
            raise ValueError(f"file ends inside a binary array ({count} values of "
                             f"{np.dtype(dtype).itemsize} bytes expected at byte {self.pos}, "
                             f"{len(self.data) - self.pos} bytes left)")
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def ascii(self, count: int) -> NDArray[np.float64]:
        vals: list[str] = []
        while len(vals) < count:
            text = self.line()
            if text is None:
                raise ValueError(f"file ends inside an ASCII array ({count} values "
                                 f"expected, {len(vals)} found)")
            vals.extend(text.split())
        return np.asarray(vals[:count], dtype=np.float64)

    def values(self, binary: bool, count: int, vtk_type: str) -> NDArray[np.generic]:
        dt = _DTYPES.get(vtk_type.lower())
        if dt is None:
            raise ValueError(f"unknown VTK data type {vtk_type!r}")
        return self.binary(count, dt) if binary else self.ascii(count)

    def skip_metadata(self) -> None:
        """Skip a METADATA block (it ends at the first empty line)."""
        while (text := self.raw_line()) is not None and text:
            pass


def read_vtk_polydata(path: str | Path) -> Surface:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a legacy POLYDATA file.

    Raises:
        InvalidAirwayMap: a file that is not a readable legacy POLYDATA surface.
    """
    return parse_file(path, _read_legacy, "VTK POLYDATA")


def _legacy_cells(cur: _Cursor, binary: bool, n: int, size: int
                  ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """One cell section as (connectivity, offsets with a leading 0)."""
    save = cur.pos
    nxt = cur.line()
    if nxt is not None and nxt.upper().startswith("OFFSETS"):  # file version 5.1
        offsets = cur.values(binary, n, nxt.split()[1]).astype(np.int64)
        hdr = cur.line() or ""
        if not hdr.upper().startswith("CONNECTIVITY"):
            raise ValueError(f"OFFSETS not followed by CONNECTIVITY (found {hdr[:40]!r})")
        conn = cur.values(binary, size, hdr.split()[1]).astype(np.int64)
        if n == 0:
            offsets = np.zeros(1, np.int64)
        return conn, offsets
    cur.pos = save
    flat = (cur.binary(size, ">i4") if binary else cur.ascii(size)).astype(np.int64)
    if size == 4 * n and np.all(flat[::4] == 3):  # all triangles: fast path
        return flat.reshape(n, 4)[:, 1:].ravel(), np.arange(n + 1, dtype=np.int64) * 3
    counts = np.empty(n, np.int64)
    keep = np.ones(size, bool)
    i = 0
    for c in range(n):
        if i >= size:
            raise ValueError(f"cell {c} of {n} starts past the {size} listed values")
        k = int(flat[i])
        if k < 0 or i + 1 + k > size:
            raise ValueError(f"cell {c} claims {k} vertices, past the {size} listed values")
        counts[c] = k
        keep[i] = False
        i += k + 1
    if i != size:
        raise ValueError(f"cells use {i} values but the header says {size}")
    return flat[keep], np.concatenate([[0], np.cumsum(counts)])


def _skip_field(cur: _Cursor, binary: bool, n_arrays: int) -> None:
    for _ in range(n_arrays):
        words = (cur.line() or "").split()
        if len(words) >= 1 and words[0].upper() == "METADATA":
            cur.skip_metadata()
            words = (cur.line() or "").split()
        if words and words[0].upper() == "NULL_ARRAY":
            continue
        if len(words) < 4:
            raise ValueError(f"bad FIELD array header {' '.join(words)!r}")
        cur.values(binary, int(words[1]) * int(words[2]), words[3])


def _read_legacy(data: bytes) -> Surface:
    cur = _Cursor(data)
    first = cur.line() or ""
    if not first.lower().startswith("# vtk datafile"):
        raise ValueError("not a legacy VTK file (no '# vtk DataFile' header)")
    cur.raw_line()  # title, may be empty
    fmt = (cur.line() or "").upper()
    if fmt not in ("ASCII", "BINARY"):
        raise ValueError(f"expected ASCII or BINARY on line 3, got {fmt[:40]!r}")
    binary = fmt == "BINARY"
    points: NDArray[np.float64] | None = None
    tris: list[NDArray[np.int64]] = []
    while (text := cur.line()) is not None:
        words = text.split()
        key = words[0].upper()
        if key == "DATASET":
            if len(words) < 2 or words[1].upper() != "POLYDATA":
                raise ValueError(f"dataset is {' '.join(words[1:]) or 'missing'}, not POLYDATA")
        elif key == "POINTS":
            n = int(words[1])
            raw = cur.values(binary, 3 * n, words[2])
            points = np.asarray(raw, dtype=np.float64).reshape(n, 3)
        elif key in ("POLYGONS", "TRIANGLE_STRIPS", "VERTICES", "LINES"):
            conn, offsets = _legacy_cells(cur, binary, int(words[1]), int(words[2]))
            if key in ("POLYGONS", "TRIANGLE_STRIPS"):
                tris.append(triangulate(conn, offsets, strips=key == "TRIANGLE_STRIPS"))
        elif key == "METADATA":
            cur.skip_metadata()
        elif key == "FIELD":
            _skip_field(cur, binary, int(words[2]))
        elif key in ("POINT_DATA", "CELL_DATA"):
            break  # attributes follow; the geometry is complete
        else:
            raise ValueError(f"unexpected section {text[:40]!r} at byte {cur.pos}")
    if points is None:
        raise ValueError("no POINTS section")
    faces = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    check_indices(points, faces)
    return points, faces


def write_vtk_polydata(path: str | Path, vertices: NDArray[np.floating],
                       faces: NDArray[np.integer], binary: bool = True,
                       title: str = "breathvl airway surface") -> None:
    """Write a legacy VTK (file version 4.2) POLYDATA surface.

    Args:
        vertices: (V, 3), mm; written as ``double`` (lossless).
        faces: (F, 3) vertex indices; written as int32 POLYGONS.
        binary: BINARY (big-endian, as the legacy format requires) or ASCII
            (17 significant digits, also lossless).
    """
    v, f = as_surface(vertices, faces)
    if len(f) and (f.min() < 0 or f.max() >= max(len(v), 1) or len(v) > 2**31 - 1):
        raise InvalidAirwayMap(f"{path}: face indices out of range for {len(v)} vertices")
    title = title.replace("\n", " ")[:255]
    head = (f"# vtk DataFile Version 4.2\n{title}\n{'BINARY' if binary else 'ASCII'}\n"
            f"DATASET POLYDATA\nPOINTS {len(v)} double\n").encode()
    cells = np.concatenate([np.full((len(f), 1), 3, np.int64), f], axis=1)
    poly = f"POLYGONS {len(f)} {4 * len(f)}\n".encode()
    if binary:
        body = (head + v.astype(">f8").tobytes() + b"\n" + poly
                + cells.astype(">i4").tobytes() + b"\n")
    else:
        pts = "\n".join(" ".join(repr(float(x)) for x in row) for row in v)
        tri = "\n".join(" ".join(str(int(i)) for i in row) for row in cells)
        body = head + pts.encode() + b"\n" + poly + tri.encode() + b"\n"
    Path(path).write_bytes(body)
