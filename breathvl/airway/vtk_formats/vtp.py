"""VTK XML PolyData ``.vtp`` surfaces (ParaView's), read and written.

Points, Polys and Strips of every Piece; DataArray ``format`` ascii, binary
(base64, UInt32 or UInt64 headers, uncompressed or ``vtkZLibDataCompressor`` /
``vtkLZMADataCompressor`` blocks) and appended (raw or base64 encoding); both byte
orders. Verts and Lines are ignored.
"""

from __future__ import annotations

import base64
import binascii
import lzma
import re
import zlib
from pathlib import Path
from xml.etree import ElementTree as ET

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

_XML_DTYPES = {"Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4",
               "UInt32": "u4", "Int64": "i8", "UInt64": "u8", "Float32": "f4",
               "Float64": "f8", "Char": "i1", "Int": "i4", "Float": "f4"}

VTP_BLOCK_SIZE = 32768  # uncompressed bytes per zlib block, VTK's default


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
    return parse_file(path, _read_vtp, "VTP")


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
            faces = triangulate(conn, np.concatenate([[0], ends]), strips=section == "Strips")
            try:
                check_indices(points, faces)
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
    v, f = as_surface(vertices, faces)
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
