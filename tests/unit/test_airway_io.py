"""Round trips of centerline.json, meshes and map blobs; bad files."""

from __future__ import annotations

import base64
import os
import struct
import zipfile
import zlib
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest

from breathvl.airway import io
from breathvl.airway.map import AirwayMap
from breathvl.airway.vtk_formats.legacy import read_vtk_polydata, write_vtk_polydata
from breathvl.airway.vtk_formats.vtp import VTP_BLOCK_SIZE, read_vtp, write_vtp
from breathvl.errors import InvalidAirwayMap

REAL = Path(os.environ.get("BREATHVL_REAL_DATA")
            or Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real")
SLICER_MESH = REAL / "ai-copilot-siliconmodel3" / "AirwayModel_Peach_siliconmodel3.vtk"


def _triangles(mesh) -> np.ndarray:
    """Canonical (F, 9) triangle coordinates: each triangle rotated (winding kept)
    to start at its lexicographically smallest corner, rows sorted."""
    tri = np.round(np.asarray(mesh.vertices)[np.asarray(mesh.faces)], 4)
    keys = tri[:, :, 0] * 1e8 + tri[:, :, 1] * 1e4 + tri[:, :, 2]
    first = np.argmin(keys, axis=1)
    idx = (first[:, None] + np.arange(3)[None, :]) % 3
    rot = np.take_along_axis(tri, idx[:, :, None], axis=1).reshape(-1, 9)
    return rot[np.lexsort(rot.T[::-1])]


def test_centerline_json_round_trip_is_exact(tmp_path, small_tree):
    tree = small_tree.with_landmarks({"RMB": np.array([1.0, 2.0, 3.0])})
    io.write_centerline(tmp_path / "c.json", tree)
    back = io.read_centerline(tmp_path / "c.json")
    assert back.names == tree.names and back.orientation == "LPS"
    for a, b in zip(tree, back, strict=True):
        assert (a.parent, a.children, a.generation) == (b.parent, b.children, b.generation)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.radii, b.radii)
    np.testing.assert_array_equal(back["RMB"].landmark, [1.0, 2.0, 3.0])
    assert back["LMB"].landmark is None


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj", ".vtk", ".vtp", ".vtu"])
def test_mesh_round_trip_keeps_vertices_and_faces(tmp_path, small_mesh, suffix):
    io.write_mesh(tmp_path / f"m{suffix}", small_mesh)
    back = io.read_mesh(tmp_path / f"m{suffix}")
    assert len(back.vertices) == len(small_mesh.vertices)
    assert len(back.faces) == len(small_mesh.faces)
    np.testing.assert_allclose(_triangles(back), _triangles(small_mesh), atol=2e-4)


def test_mesh_round_trip_vtp(tmp_path, small_mesh):
    io.write_mesh(tmp_path / "m.vtp", small_mesh)
    back = io.read_mesh(tmp_path / "m.vtp")
    assert len(back.faces) == len(small_mesh.faces)


def _write_ascii_polydata(path, mesh) -> None:
    lines = ["# vtk DataFile Version 4.2", "test", "ASCII", "DATASET POLYDATA",
             f"POINTS {len(mesh.vertices)} float"]
    lines += [" ".join(f"{x:.6f}" for x in v) for v in mesh.vertices]
    lines.append(f"POLYGONS {len(mesh.faces)} {4 * len(mesh.faces)}")
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")


def test_legacy_vtk_polydata_is_read_by_read_mesh(tmp_path, small_mesh):
    _write_ascii_polydata(tmp_path / "p.vtk", small_mesh)
    back = io.read_mesh(tmp_path / "p.vtk")
    np.testing.assert_allclose(_triangles(back), _triangles(small_mesh), atol=2e-4)


def test_read_mesh_reads_legacy_vtk_polydata(tmp_path, small_mesh):
    _write_ascii_polydata(tmp_path / "p.vtk", small_mesh)
    assert len(io.read_mesh(tmp_path / "p.vtk").faces) == len(small_mesh.faces)


def test_map_blob_round_trip_is_exact(small_map):
    amap = AirwayMap(small_map.mesh, small_map.tree, {"seed": 3})
    back = io.map_from_blob(io.map_to_blob(amap))
    np.testing.assert_array_equal(back.mesh.vertices, amap.mesh.vertices)
    np.testing.assert_array_equal(back.mesh.faces, amap.mesh.faces)
    assert back.meta == {"seed": 3}
    assert io.tree_to_dict(back.tree) == io.tree_to_dict(amap.tree)


def test_corrupt_blob_raises_invalid_map(small_map):
    blob = io.map_to_blob(small_map)
    with pytest.raises(InvalidAirwayMap, match="corrupt airway map blob"):
        io.map_from_blob(blob[: len(blob) // 2])
    with pytest.raises(InvalidAirwayMap, match="bad magic"):
        io.map_from_blob(b"PK\x03\x04 not a map")


def test_a_blob_that_unpacks_to_more_than_the_limit_is_refused_before_unpacking(small_map):
    blob = io.map_to_blob(small_map)
    with pytest.raises(InvalidAirwayMap, match="unpacks to .* more than the 1000 allowed"):
        io.map_from_blob(blob, max_unpacked=1000)


def test_a_zip_bomb_blob_is_refused(small_map):
    # 64 MiB of zeros compress to ~64 KiB: claims 64x its default budget at a 64 KiB cost
    buf = BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in ("vertices.npy", "faces.npy", "tree.npy", "meta.npy"):
            zf.writestr(name, bytes(16 << 20))
    with pytest.raises(InvalidAirwayMap, match="unpacks to 67108864 bytes"):
        io.map_from_blob(io.BLOB_MAGIC + buf.getvalue(), max_unpacked=1 << 20)


def test_a_blob_with_foreign_members_is_refused(small_map):
    buf = BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("../../etc/passwd.npy", b"x")
    with pytest.raises(InvalidAirwayMap, match="members"):
        io.map_from_blob(io.BLOB_MAGIC + buf.getvalue())


def test_missing_and_garbage_files_raise_invalid_map(tmp_path):
    with pytest.raises(InvalidAirwayMap, match="does not exist"):
        io.read_mesh(tmp_path / "nope.ply")
    with pytest.raises(InvalidAirwayMap, match="does not exist"):
        io.read_centerline(tmp_path / "nope.json")
    (tmp_path / "g.stl").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(InvalidAirwayMap, match="g.stl"):
        io.read_mesh(tmp_path / "g.stl")
    (tmp_path / "g.vtk").write_text("# vtk DataFile Version 4.2\nx\nASCII\nDATASET POLYDATA\n"
                                    "POINTS 3 float\n0 0 0 1 0\n")
    with pytest.raises(InvalidAirwayMap, match="g.vtk"):
        io.read_mesh(tmp_path / "g.vtk")
    (tmp_path / "g.json").write_text("{not json")
    with pytest.raises(InvalidAirwayMap, match="not valid JSON"):
        io.read_centerline(tmp_path / "g.json")
    (tmp_path / "m.xyz").write_text("1 2 3")
    with pytest.raises(InvalidAirwayMap, match="unsupported mesh format"):
        io.read_mesh(tmp_path / "m.xyz")


def test_save_then_load_map_validates(tmp_path, small_map):
    io.save_map(tmp_path, small_map)
    amap = io.load_map(tmp_path / "airway.ply", tmp_path / "centerline.json")
    assert amap.tree.names == ("Trachea", "RMB", "LMB")
    assert amap.mesh.is_watertight


# --------------------------------------------------------------------- VTK formats

# A tetrahedron with outward winding; coordinates exact in float32.
TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)


def _vtp_payload(data: bytes, endian: str, compressed: bool, base64_encoded: bool) -> bytes:
    """One DataArray's bytes under a UInt32 header, built by hand from the VTK XML spec:
    ``[nbytes] data`` or ``[nblocks=1, blocksize, lastsize, csize] zlib(data)``; in
    base64 the compressed header and blocks are encoded apart, as VTK does."""
    if compressed:
        packed = zlib.compress(data)
        head = struct.pack(endian + "4I", 1, len(data), len(data), len(packed))
        if base64_encoded:
            return base64.b64encode(head) + base64.b64encode(packed)
        return head + packed
    out = struct.pack(endian + "I", len(data)) + data
    return base64.b64encode(out) if base64_encoded else out


def _tetra_vtp(fmt: str, byte_order: str, compressed: bool, encoding: str = "raw") -> bytes:
    """The tetrahedron as a VTP file: Float32 points, Int32 connectivity, Int64 offsets,
    DataArrays inline base64 (``fmt="binary"``) or appended (raw or base64)."""
    e = "<" if byte_order == "LittleEndian" else ">"
    arrays = [("Points", "Float32", ' NumberOfComponents="3"', TETRA_V.astype(e + "f4")),
              ("connectivity", "Int32", "", TETRA_F.astype(e + "i4")),
              ("offsets", "Int64", "", np.array([3, 6, 9, 12], dtype=e + "i8"))]
    b64 = fmt == "binary" or encoding == "base64"
    payloads = [_vtp_payload(a[3].tobytes(), e, compressed, b64) for a in arrays]
    elements, offset = [], 0
    for (name, vtype, comps, _), payload in zip(arrays, payloads, strict=True):
        if fmt == "binary":
            elements.append(f'<DataArray type="{vtype}" Name="{name}"{comps} format="binary">'
                            f"\n{payload.decode()}\n</DataArray>")
        else:
            elements.append(f'<DataArray type="{vtype}" Name="{name}"{comps} '
                            f'format="appended" offset="{offset}"/>')
            offset += len(payload)
    comp = ' compressor="vtkZLibDataCompressor"' if compressed else ""
    head = (f'<?xml version="1.0"?>\n<VTKFile type="PolyData" version="0.1" '
            f'byte_order="{byte_order}"{comp}>\n<PolyData>\n'
            '<Piece NumberOfPoints="4" NumberOfPolys="4">\n'
            f"<Points>{elements[0]}</Points>\n<Polys>{elements[1]}{elements[2]}</Polys>\n"
            "</Piece>\n</PolyData>\n")
    if fmt == "binary":
        return (head + "</VTKFile>\n").encode()
    return (head.encode() + f'<AppendedData encoding="{encoding}">\n   _'.encode()
            + b"".join(payloads) + b"\n</AppendedData>\n</VTKFile>\n")


@pytest.mark.parametrize(("fmt", "byte_order", "compressed", "encoding"), [
    ("appended", "LittleEndian", False, "raw"),
    ("appended", "BigEndian", True, "raw"),
    ("appended", "LittleEndian", True, "base64"),
    ("appended", "BigEndian", False, "base64"),
    ("binary", "BigEndian", False, "raw"),
    ("binary", "LittleEndian", True, "raw"),
])
def test_vtp_reader_decodes_hand_built_binary_and_appended_arrays(
        tmp_path, fmt, byte_order, compressed, encoding):
    (tmp_path / "t.vtp").write_bytes(_tetra_vtp(fmt, byte_order, compressed, encoding))
    vertices, faces = read_vtp(tmp_path / "t.vtp")
    np.testing.assert_array_equal(vertices, TETRA_V)
    np.testing.assert_array_equal(faces, TETRA_F)
    assert io.read_mesh(tmp_path / "t.vtp").is_watertight


ASCII_VTP = """<?xml version="1.0"?>
<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian">
  <PolyData>
    <Piece NumberOfPoints="5" NumberOfPolys="2" NumberOfStrips="1">
      <Points>
        <DataArray type="Float64" NumberOfComponents="3" format="ascii">
          0 0 0  1 0 0  1 1 0  0 1 0  0.5 0.5 0.25
        </DataArray>
      </Points>
      <Polys>
        <DataArray type="Int64" Name="connectivity" format="ascii">0 1 4  1 2 3 4</DataArray>
        <DataArray type="Int64" Name="offsets" format="ascii">3 7</DataArray>
      </Polys>
      <Strips>
        <DataArray type="Int32" Name="connectivity" format="ascii">0 1 2 3</DataArray>
        <DataArray type="Int32" Name="offsets" format="ascii">4</DataArray>
      </Strips>
    </Piece>
  </PolyData>
</VTKFile>
"""


def test_vtp_reader_reads_hand_written_ascii_with_quad_and_strip(tmp_path):
    (tmp_path / "a.vtp").write_text(ASCII_VTP)
    vertices, faces = read_vtp(tmp_path / "a.vtp")
    assert vertices.shape == (5, 3) and vertices[4].tolist() == [0.5, 0.5, 0.25]
    # triangle; quad 1-2-3-4 fanned from 1; strip 0-1-2-3 with the odd triangle flipped
    assert faces.tolist() == [[0, 1, 4], [1, 2, 3], [1, 3, 4], [0, 1, 2], [2, 1, 3]]


def test_vtp_writer_writes_zlib_base64_float64_int64(tmp_path, small_mesh):
    from xml.etree import ElementTree as ET

    write_vtp(tmp_path / "t.vtp", TETRA_V, TETRA_F)
    root = ET.parse(tmp_path / "t.vtp").getroot()
    assert root.attrib["compressor"] == "vtkZLibDataCompressor"
    assert root.attrib["header_type"] == "UInt64"
    arrays = {a.get("Name"): a for a in root.iter("DataArray")}
    assert {n: (a.get("type"), a.get("format")) for n, a in arrays.items()} == {
        "Points": ("Float64", "binary"), "connectivity": ("Int64", "binary"),
        "offsets": ("Int64", "binary")}
    # decode the points by the spec: a 32-byte UInt64 header [1 block, blocksize,
    # lastsize=96, csize], base64 on its own (44 characters), then the zlib block
    text = arrays["Points"].text.strip()
    nb, _, last, csize = np.frombuffer(base64.b64decode(text[:44]), "<u8")
    assert (nb, last) == (1, 4 * 3 * 8)
    packed = base64.b64decode(text[44:])
    assert len(packed) == csize
    np.testing.assert_array_equal(np.frombuffer(zlib.decompress(packed), "<f8").reshape(4, 3),
                                  TETRA_V)
    # a mesh of several 32 KiB blocks comes back exactly
    write_vtp(tmp_path / "m.vtp", small_mesh.vertices, small_mesh.faces)
    assert small_mesh.vertices.nbytes > 4 * VTP_BLOCK_SIZE
    vertices, faces = read_vtp(tmp_path / "m.vtp")
    np.testing.assert_array_equal(vertices, small_mesh.vertices)
    np.testing.assert_array_equal(faces, small_mesh.faces)


@pytest.mark.parametrize("binary", [True, False])
def test_legacy_vtk_writer_round_trip_is_exact(tmp_path, small_mesh, binary):
    write_vtk_polydata(tmp_path / "m.vtk", small_mesh.vertices, small_mesh.faces,
                                   binary=binary)
    data = (tmp_path / "m.vtk").read_bytes()
    assert data.split(b"\n")[2] == (b"BINARY" if binary else b"ASCII")
    if binary:  # the legacy format is big-endian
        assert small_mesh.vertices.astype(">f8").tobytes() in data
    vertices, faces = read_vtk_polydata(tmp_path / "m.vtk")
    np.testing.assert_array_equal(vertices, small_mesh.vertices)
    np.testing.assert_array_equal(faces, small_mesh.faces)


def test_legacy_vtk_triangle_strip_and_quad_fan(tmp_path):
    (tmp_path / "s.vtk").write_text(
        "# vtk DataFile Version 3.0\nstrip\nASCII\nDATASET POLYDATA\n"
        "POINTS 6 float\n0 0 0 0 1 0 1 0 0 1 1 0 2 0 0 2 1 0\n"
        "POLYGONS 1 6\n5 0 2 4 5 1\n"
        "TRIANGLE_STRIPS 1 6\n5 0 1 2 3 4\n"
        "CELL_DATA 2\nSCALARS s float 1\nLOOKUP_TABLE default\n1 2\n")
    vertices, faces = read_vtk_polydata(tmp_path / "s.vtk")
    assert len(vertices) == 6
    # pentagon 0-2-4-5-1 fanned from 0, then the strip with alternating winding
    assert faces.tolist() == [[0, 2, 4], [0, 4, 5], [0, 5, 1],
                              [0, 1, 2], [2, 1, 3], [2, 3, 4]]


def test_legacy_vtk_skips_field_and_metadata_blocks(tmp_path):
    (tmp_path / "f.vtk").write_text(
        "# vtk DataFile Version 5.1\nmeta\nASCII\nDATASET POLYDATA\n"
        "FIELD FieldData 1\nlabel 1 2 int\n7 8\n"
        "POINTS 3 double\n0 0 0 1 0 0 0 1 0\n"
        "METADATA\nINFORMATION 1\nNAME L2_NORM_RANGE LOCATION vtkDataArray\nDATA 2 0 1\n\n"
        "POLYGONS 2 3\nOFFSETS vtktypeint64\n0 3\nCONNECTIVITY vtktypeint64\n0 1 2\n")
    vertices, faces = read_vtk_polydata(tmp_path / "f.vtk")
    assert faces.tolist() == [[0, 1, 2]] and vertices[2].tolist() == [0, 1, 0]


def _corrupt_cases(tmp_path, small_mesh) -> dict[str, tuple[bytes, str]]:
    write_vtp(tmp_path / "ok.vtp", small_mesh.vertices, small_mesh.faces)
    vtp = (tmp_path / "ok.vtp").read_bytes()
    write_vtk_polydata(tmp_path / "ok.vtk", small_mesh.vertices, small_mesh.faces)
    vtk = (tmp_path / "ok.vtk").read_bytes()
    appended = _tetra_vtp("appended", "LittleEndian", True)
    cut = appended.index(b"\n</AppendedData>")
    return {
        "half.vtp": (vtp[: len(vtp) // 2], "not valid XML"),
        "cut_block.vtp": (appended[: cut - 5] + appended[cut:], "DataArray 'offsets'"),
        "bad_b64.vtp": (vtp.replace(b'format="binary">\n          ',
                                    b'format="binary">\n          #', 1), "DataArray 'Points'"),
        "count.vtp": (ASCII_VTP.replace('NumberOfPoints="5"', 'NumberOfPoints="6"').encode(),
                      "NumberOfPoints=6 needs 18"),
        "index.vtp": (ASCII_VTP.replace(">0 1 4 ", ">0 1 9 ").encode(),
                      "index 9 out of range 0..4"),
        "lz4.vtp": (vtp.replace(b"vtkZLibDataCompressor", b"vtkLZ4DataCompressor"),
                    "unsupported compressor"),
        "grid.vtp": (ASCII_VTP.replace('"PolyData"', '"UnstructuredGrid"').encode(),
                     "not 'PolyData'"),
        "short.vtk": (vtk[:-100], "file ends inside a binary array"),
        "cells.vtk": (b"# vtk DataFile Version 4.2\nx\nASCII\nDATASET POLYDATA\n"
                      b"POINTS 3 float\n0 0 0 1 0 0 0 1 0\nPOLYGONS 1 4\n5 0 1 2\n",
                      "cell 0 claims 5 vertices"),
    }


def test_corrupt_vtk_files_raise_invalid_map_naming_file_and_problem(tmp_path, small_mesh):
    for name, (content, problem) in _corrupt_cases(tmp_path, small_mesh).items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(InvalidAirwayMap) as info:
            io.read_mesh(tmp_path / name)
        assert name in str(info.value) and problem in str(info.value), (name, str(info.value))


@pytest.mark.realdata
@pytest.mark.skipif(not SLICER_MESH.is_file(), reason=f"real data not found at {REAL} (set "
                    "BREATHVL_REAL_DATA to the folder holding ai-copilot-siliconmodel3/)")
def test_read_mesh_reads_real_slicer_polydata():
    mesh = io.read_mesh(SLICER_MESH)
    assert (len(mesh.vertices), len(mesh.faces)) == (37294, 74584)
