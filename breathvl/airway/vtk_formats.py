"""VTK surface files without a VTK dependency: legacy ``.vtk`` POLYDATA (3D Slicer's
default surface export) and XML PolyData ``.vtp`` (ParaView's), read and written.

meshio 5.3 reads legacy VTK only as UNSTRUCTURED_GRID and the structured types and has
no VTP format, so :func:`breathvl.airway.io.read_mesh` routes these two here.

Legacy POLYDATA: POINTS and POLYGONS / TRIANGLE_STRIPS, ASCII or BINARY (big-endian),
file versions 2-4 and 5.1 (OFFSETS / CONNECTIVITY); dataset FIELD data and METADATA
blocks are skipped, VERTICES and LINES ignored, POINT_DATA / CELL_DATA end the read.

VTP: Points, Polys and Strips of every Piece; DataArray ``format`` ascii, binary
(base64, UInt32 or UInt64 headers, uncompressed or ``vtkZLibDataCompressor`` /
``vtkLZMADataCompressor`` blocks) and appended (raw or base64 encoding); both byte
orders. Verts and Lines are ignored.

Every reader returns vertices (V, 3) float64 and triangles (F, 3) int64: polygons with
more than three corners are fan-triangulated, strips split with alternating winding
(degenerate strip triangles dropped).
"""

from __future__ import annotations

import base64
import binascii
import lzma
import re
import zlib
from collections.abc import Callable
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import trimesh
from numpy.typing import NDArray

from breathvl.errors import InvalidAirwayMap

Surface = tuple[NDArray[np.float64], NDArray[np.int64]]

_DTYPES = {"float": ">f4", "double": ">f8", "int": ">i4", "unsigned_int": ">u4",
           "long": ">i8", "unsigned_long": ">u8", "vtktypeint64": ">i8", "vtktypeint32": ">i4",
           "vtkidtype": ">i8", "short": ">i2", "unsigned_short": ">u2", "char": ">i1",
           "unsigned_char": ">u1", "bit": ">u1"}

_XML_DTYPES = {"Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4",
               "UInt32": "u4", "Int64": "i8", "UInt64": "u8", "Float32": "f4",
               "Float64": "f8", "Char": "i1", "Int": "i4", "Float": "f4"}

VTP_BLOCK_SIZE = 32768  # uncompressed bytes per zlib block, VTK's default


def is_vtk_polydata(path: str | Path) -> bool:
    """True for a legacy ``.vtk`` file whose dataset is POLYDATA."""
    p = Path(path)
    if p.suffix.lower() != ".vtk" or not p.is_file():
        return False
    with p.open("rb") as f:
        head = f.read(1024)
    return b"DATASET POLYDATA" in head.upper()


def read_surface(path: str | Path) -> trimesh.Trimesh:
    """Read any supported surface file; the same as
    :func:`breathvl.airway.io.read_mesh` (kept for callers of the old name)."""
    from breathvl.airway.io import read_mesh

    return read_mesh(path)


# --------------------------------------------------------------------- triangulation

def _triangulate(conn: NDArray[np.int64], offsets: NDArray[np.int64], strips: bool
                 ) -> NDArray[np.int64]:
    """Triangles (F, 3) of cells ``conn[offsets[i]:offsets[i + 1]]``, in cell order.

    Polygons are fanned from their first corner; strip triangle ``j`` is
    ``(s[j], s[j+1], s[j+2])`` for even ``j`` and ``(s[j+1], s[j], s[j+2])`` for odd
    ``j``, so every triangle keeps the strip's orientation. Cells with fewer than three
    vertices give nothing.
    """
    starts, sizes = offsets[:-1], np.diff(offsets)
    if np.any(sizes < 0):
        raise ValueError("cell offsets decrease")
    if len(offsets) and (offsets[0] < 0 or offsets[-1] > len(conn)):
        raise ValueError(f"cell offsets run past the {len(conn)} connectivity entries")
    tris: list[NDArray[np.int64]] = []
    order: list[NDArray[np.int64]] = []  # (cell index, triangle within cell) per triangle
    for k in np.unique(sizes):
        if k < 3:
            continue
        cell_ids = np.flatnonzero(sizes == k)
        cells = conn[starts[cell_ids, None] + np.arange(k)[None, :]]  # (n, k)
        if strips:
            a, b, c = cells[:, :-2].copy(), cells[:, 1:-1].copy(), cells[:, 2:]
            odd = (np.arange(k - 2) % 2 == 1)[None, :].repeat(len(cells), axis=0)
            a[odd], b[odd] = cells[:, 1:-1][odd], cells[:, :-2][odd]
        else:
            a, b, c = np.repeat(cells[:, :1], k - 2, axis=1), cells[:, 1:-1], cells[:, 2:]
        t = np.stack([a, b, c], axis=2).reshape(-1, 3)
        key = np.stack([np.repeat(cell_ids, k - 2), np.tile(np.arange(k - 2), len(cells))], 1)
        if strips:
            keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
            t, key = t[keep], key[keep]
        tris.append(t)
        order.append(key)
    if not tris:
        return np.zeros((0, 3), np.int64)
    t, key = np.concatenate(tris), np.concatenate(order)
    return t[np.lexsort((key[:, 1], key[:, 0]))].astype(np.int64)


def _check_indices(points: NDArray[np.float64], faces: NDArray[np.int64]) -> None:
    if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
        bad = int(faces.min()) if faces.min() < 0 else int(faces.max())
        raise ValueError(f"triangle vertex index {bad} out of range 0..{len(points) - 1}")


def _as_surface(vertices: NDArray[np.floating], faces: NDArray[np.integer]
                ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (V, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
    return v, f


# --------------------------------------------------------------------- legacy POLYDATA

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
    return _parse_file(path, _read_legacy, "VTK POLYDATA")


def _parse_file(path: str | Path, parse: Callable[[bytes], Surface], what: str) -> Surface:
    """Run ``parse`` on the file's bytes; any parsing failure becomes InvalidAirwayMap."""
    p = Path(path)
    try:
        return parse(p.read_bytes())
    except InvalidAirwayMap:
        raise
    except Exception as e:  # corrupt files raise anything from the parsing
        raise InvalidAirwayMap(f"{p}: cannot read {what}: {e}") from None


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
                tris.append(_triangulate(conn, offsets, strips=key == "TRIANGLE_STRIPS"))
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
    _check_indices(points, faces)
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
    v, f = _as_surface(vertices, faces)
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


# --------------------------------------------------------------------- XML PolyData

def _b64decode(text: bytes) -> bytes:
    """Decode base64 that may be several encodings run together (VTK encodes a
    compressed array's header apart from its blocks, so padding can sit mid-string)."""
    text = re.sub(rb"\s+", b"", text)
    out = []
    for piece in re.findall(rb"[^=]*=*", text):
        if piece:
            out.append(base64.b64decode(piece, validate=True))
    return b"".join(out)


class _VtpFile:
    """The parsed XML tree of a ``.vtp`` file and its appended data block."""

    def __init__(self, data: bytes) -> None:
        self.appended: bytes = b""
        self.appended_base64 = False
        start = data.find(b"<AppendedData")
        if start >= 0:
            tag_end = data.find(b">", start)
            marker = data.find(b"_", tag_end)
            end = data.rfind(b"</AppendedData>")
            if tag_end < 0 or marker < 0:
                raise ValueError("AppendedData has no '_' marker before its data")
            if end < marker:
                raise ValueError("file ends inside AppendedData (no </AppendedData>)")
            self.appended = data[marker + 1:end]
            data = data[:tag_end + 1] + data[end:]
        try:
            self.root = ET.fromstring(data)
        except ET.ParseError as e:
            raise ValueError(f"not valid XML: {e}") from None
        if self.root.tag != "VTKFile":
            raise ValueError(f"root element is <{self.root.tag}>, not <VTKFile>")
        kind = self.root.get("type")
        if kind != "PolyData":
            raise ValueError(f"VTKFile type is {kind!r}, not 'PolyData'")
        order = self.root.get("byte_order", "LittleEndian")
        if order not in ("LittleEndian", "BigEndian"):
            raise ValueError(f"unknown byte_order {order!r}")
        self.endian = "<" if order == "LittleEndian" else ">"
        header = self.root.get("header_type", "UInt32")
        if header not in ("UInt32", "UInt64"):
            raise ValueError(f"unknown header_type {header!r}")
        self.header_dtype = np.dtype(self.endian + ("u4" if header == "UInt32" else "u8"))
        compressor = self.root.get("compressor")
        if compressor not in (None, "", "vtkZLibDataCompressor", "vtkLZMADataCompressor"):
            raise ValueError(f"unsupported compressor {compressor!r} "
                             "(zlib and LZMA are supported)")
        self.compressor = compressor or None
        app = self.root.find("AppendedData")
        if app is not None:
            encoding = app.get("encoding", "raw")
            if encoding not in ("raw", "base64"):
                raise ValueError(f"unknown AppendedData encoding {encoding!r}")
            self.appended_base64 = encoding == "base64"
        offsets = sorted({int(a.get("offset", "0")) for a in self.root.iter("DataArray")
                          if a.get("format") == "appended"})
        ends = offsets[1:] + [len(self.appended)]
        self.appended_ends = {o: ends[i] for i, o in enumerate(offsets)}

    def array(self, el: ET.Element) -> NDArray[np.generic]:
        """The values of one DataArray, flat, native byte order."""
        name = el.get("Name", "?")
        try:
            return self._array(el)
        except (ValueError, binascii.Error, zlib.error, lzma.LZMAError) as e:
            raise ValueError(f"DataArray {name!r}: {e}") from None

    def _array(self, el: ET.Element) -> NDArray[np.generic]:
        type_name = el.get("type", "")
        if type_name not in _XML_DTYPES:
            raise ValueError(f"unknown type {type_name!r}")
        dtype = np.dtype(self.endian + _XML_DTYPES[type_name])
        fmt = el.get("format", "ascii")
        if fmt == "ascii":
            words = (el.text or "").split()
            return np.asarray(words, dtype=np.float64 if dtype.kind == "f" else np.int64)
        if fmt == "binary":
            raw = _b64decode((el.text or "").encode("ascii"))
        elif fmt == "appended":
            if "offset" not in el.attrib:
                raise ValueError("appended array without an offset")
            offset = int(el.get("offset", "0"))
            if offset < 0 or offset >= len(self.appended):
                raise ValueError(f"offset {offset} outside the {len(self.appended)}-byte "
                                 "appended data")
            raw = self.appended[offset:self.appended_ends[offset]]
            if self.appended_base64:
                raw = _b64decode(raw)
        else:
            raise ValueError(f"unknown format {fmt!r}")
        payload = self._unpack(raw)
        if len(payload) % dtype.itemsize:
            raise ValueError(f"{len(payload)} bytes is not a whole number of {type_name}")
        return np.frombuffer(payload, dtype=dtype).astype(dtype.newbyteorder("="))

    def _header(self, raw: bytes, count: int) -> NDArray[np.uint64]:
        size = self.header_dtype.itemsize * count
        if len(raw) < size:
            raise ValueError(f"truncated: {len(raw)} bytes, the header alone needs {size}")
        return np.frombuffer(raw, dtype=self.header_dtype, count=count).astype(np.uint64)

    def _unpack(self, raw: bytes) -> bytes:
        hs = self.header_dtype.itemsize
        if self.compressor is None:
            n = int(self._header(raw, 1)[0])
            if len(raw) < hs + n:
                raise ValueError(f"truncated: header says {n} bytes, {len(raw) - hs} present")
            return raw[hs:hs + n]
        nb = int(self._header(raw, 1)[0])
        if nb > len(raw):
            raise ValueError(f"corrupt compression header ({nb} blocks)")
        head = self._header(raw, 3 + nb)
        block, last = int(head[1]), int(head[2])
        sizes = [int(s) for s in head[3:]]
        pos = hs * (3 + nb)
        if pos + sum(sizes) > len(raw):
            raise ValueError(f"truncated: {nb} compressed blocks of {sum(sizes)} bytes, "
                             f"{len(raw) - pos} present")
        out = []
        for i, cs in enumerate(sizes):
            want = last if (i == nb - 1 and last) else block
            chunk = raw[pos:pos + cs]
            pos += cs
            if self.compressor == "vtkZLibDataCompressor":
                d = zlib.decompressobj()
                got = d.decompress(chunk, want)
                complete = d.eof
            else:
                d2 = lzma.LZMADecompressor()
                got = d2.decompress(chunk, want)
                complete = d2.eof
            if len(got) != want or not complete:
                raise ValueError(f"compressed block {i + 1} of {nb} holds {len(got)} bytes"
                                 f"{'' if complete else ' (incomplete stream)'}, "
                                 f"header says {want}")
            out.append(got)
        return b"".join(out)


def read_vtp(path: str | Path) -> Surface:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a VTK XML PolyData file
    (every Piece, vertex indices offset into one array).

    Raises:
        InvalidAirwayMap: a file that is not a readable VTP surface, naming the problem.
    """
    return _parse_file(path, _read_vtp, "VTP")


def _read_vtp(data: bytes) -> Surface:
    f = _VtpFile(data)
    poly = f.root.find("PolyData")
    if poly is None:
        raise ValueError("no <PolyData> element")
    pieces = poly.findall("Piece")
    if not pieces:
        raise ValueError("no <Piece> in <PolyData>")
    all_points: list[NDArray[np.float64]] = []
    all_faces: list[NDArray[np.int64]] = []
    base = 0
    for k, piece in enumerate(pieces):
        where = f"Piece {k}"
        n_points = int(piece.get("NumberOfPoints", "0"))
        pts_el = piece.find("Points/DataArray")
        if pts_el is None:
            if n_points:
                raise ValueError(f"{where}: {n_points} points but no <Points> DataArray")
            points = np.zeros((0, 3))
        else:
            comps = int(pts_el.get("NumberOfComponents", "1"))
            if comps != 3:
                raise ValueError(f"{where}: Points have {comps} components, expected 3")
            values = f.array(pts_el).astype(np.float64)
            if values.size != 3 * n_points:
                raise ValueError(f"{where}: {values.size} point coordinates, "
                                 f"NumberOfPoints={n_points} needs {3 * n_points}")
            points = values.reshape(n_points, 3)
        for section, count_attr in (("Polys", "NumberOfPolys"), ("Strips", "NumberOfStrips")):
            n_cells = int(piece.get(count_attr, "0"))
            sec = piece.find(section)
            if sec is None:
                if n_cells:
                    raise ValueError(f"{where}: {count_attr}={n_cells} but no <{section}>")
                continue
            arrays = {a.get("Name"): a for a in sec.findall("DataArray")}
            if "connectivity" not in arrays or "offsets" not in arrays:
                raise ValueError(f"{where}: <{section}> needs DataArrays named "
                                 "'connectivity' and 'offsets'")
            conn = f.array(arrays["connectivity"]).astype(np.int64)
            ends = f.array(arrays["offsets"]).astype(np.int64)
            if len(ends) != n_cells:
                raise ValueError(f"{where}: {len(ends)} {section} offsets, "
                                 f"{count_attr}={n_cells}")
            if n_cells and ends[-1] != len(conn):
                raise ValueError(f"{where}: last {section} offset {ends[-1]} != "
                                 f"{len(conn)} connectivity entries")
            faces = _triangulate(conn, np.concatenate([[0], ends]), strips=section == "Strips")
            try:
                _check_indices(points, faces)
            except ValueError as e:
                raise ValueError(f"{where} <{section}>: {e}") from None
            all_faces.append(faces + base)
        all_points.append(points)
        base += n_points
    points = np.concatenate(all_points)
    faces = np.concatenate(all_faces) if all_faces else np.zeros((0, 3), np.int64)
    return points, faces


def _vtp_binary(values: NDArray[np.generic], level: int) -> str:
    """Base64 of zlib blocks under a UInt64 header, header and blocks encoded apart
    (as VTK writes them)."""
    raw = np.ascontiguousarray(values).tobytes()
    blocks = [raw[i:i + VTP_BLOCK_SIZE] for i in range(0, len(raw), VTP_BLOCK_SIZE)]
    packed = [zlib.compress(b, level) for b in blocks]
    last = len(raw) % VTP_BLOCK_SIZE
    header = np.array([len(blocks), VTP_BLOCK_SIZE, last, *map(len, packed)], dtype="<u8")
    return (base64.b64encode(header.tobytes()) + base64.b64encode(b"".join(packed))).decode()


def write_vtp(path: str | Path, vertices: NDArray[np.floating], faces: NDArray[np.integer],
              level: int = 6) -> None:
    """Write a VTK XML PolyData surface: one Piece, float64 Points, int64 Polys
    connectivity / offsets, inline base64 zlib blocks (UInt64 headers, little-endian),
    which ParaView and VTK read.

    Args:
        vertices: (V, 3), mm.
        faces: (F, 3) vertex indices.
        level: zlib compression level.
    """
    v, f = _as_surface(vertices, faces)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise InvalidAirwayMap(f"{path}: face indices out of range for {len(v)} vertices")
    offsets = np.arange(1, len(f) + 1, dtype="<i8") * 3

    def arr(name: str, vtype: str, values: NDArray[np.generic], comps: str = "") -> str:
        return (f'        <DataArray type="{vtype}" Name="{name}"{comps} format="binary">\n'
                f"          {_vtp_binary(values, level)}\n        </DataArray>\n")

    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" '
        'header_type="UInt64" compressor="vtkZLibDataCompressor">\n'
        "  <PolyData>\n"
        f'    <Piece NumberOfPoints="{len(v)}" NumberOfVerts="0" NumberOfLines="0" '
        f'NumberOfStrips="0" NumberOfPolys="{len(f)}">\n'
        "      <Points>\n"
        + arr("Points", "Float64", v.astype("<f8"), ' NumberOfComponents="3"')
        + "      </Points>\n      <Polys>\n"
        + arr("connectivity", "Int64", f.astype("<i8"))
        + arr("offsets", "Int64", offsets)
        + "      </Polys>\n    </Piece>\n  </PolyData>\n</VTKFile>\n")
    Path(path).write_text(text, encoding="ascii")
