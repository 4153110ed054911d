"""Round trips of centerline.json, meshes and map blobs; bad files."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway import io
from breathvl.airway.map import AirwayMap
from breathvl.airway.vtk_legacy import read_surface
from breathvl.errors import InvalidAirwayMap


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


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj", ".vtk"])
def test_mesh_round_trip_keeps_vertices_and_faces(tmp_path, small_mesh, suffix):
    io.write_mesh(tmp_path / f"m{suffix}", small_mesh)
    back = io.read_mesh(tmp_path / f"m{suffix}")
    assert len(back.vertices) == len(small_mesh.vertices)
    assert len(back.faces) == len(small_mesh.faces)
    np.testing.assert_allclose(_triangles(back), _triangles(small_mesh), atol=2e-4)


@pytest.mark.xfail(strict=True, reason="io.write_mesh/read_mesh send .vtp to meshio 5.3.5, "
                   "which has no VTP format ('Could not deduce file format')")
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


def test_legacy_vtk_polydata_is_read_by_read_surface(tmp_path, small_mesh):
    _write_ascii_polydata(tmp_path / "p.vtk", small_mesh)
    back = read_surface(tmp_path / "p.vtk")
    np.testing.assert_allclose(_triangles(back), _triangles(small_mesh), atol=2e-4)


@pytest.mark.xfail(strict=True, reason="io.read_mesh uses meshio, whose legacy VTK reader "
                   "rejects POLYDATA (3D Slicer's surface export); see vtk_legacy.py")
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
        read_surface(tmp_path / "g.vtk")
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
