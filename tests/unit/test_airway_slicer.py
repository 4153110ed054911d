"""breathvl.airway.slicer and ``breathvl map export --slicer``: the airway surface
and the centerline as 3D Slicer files in RAS, the frame of the OpenIGTLink
transforms: an LPS map is flipped (x, y), a RAS map kept, a map without an
orientation refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from breathvl.airway.io import save_map
from breathvl.airway.map import AirwayMap
from breathvl.airway.slicer import MAX_CURVE_POINTS, export_slicer
from breathvl.airway.tree import CenterlineTree
from breathvl.cli import main as breathvl_main

FLIP = np.array([-1.0, -1.0, 1.0])


def _with_orientation(amap: AirwayMap, orientation: str | None) -> AirwayMap:
    tree = CenterlineTree(list(amap.tree), orientation=orientation)
    return AirwayMap(amap.mesh, tree, amap.meta)


@pytest.mark.parametrize("orientation", ["LPS", "RAS"])
def test_the_model_and_curves_are_in_ras(small_map: AirwayMap, tmp_path: Path,
                                         orientation: str) -> None:
    amap = _with_orientation(small_map, orientation)
    record = export_slicer(amap, tmp_path)
    flip = FLIP if orientation == "LPS" else np.ones(3)
    stl = tmp_path / "airway.stl"
    assert b"SPACE=RAS" in stl.read_bytes()[:80]
    mesh = trimesh.load(stl, force="mesh")
    expected = np.asarray(amap.mesh.vertices)[np.asarray(amap.mesh.faces)] * flip
    np.testing.assert_allclose(mesh.vertices[mesh.faces].reshape(-1, 3),
                               expected.reshape(-1, 3), atol=1e-4)  # float32 in STL
    # a proper rotation: the inside stays inside (the flipped mesh is still watertight
    # with outward normals)
    assert mesh.is_watertight and mesh.volume > 0
    assert record["from_orientation"] == orientation and record["coordinate_system"] == "RAS"
    assert set(record["curves"]) == {b.name for b in amap.tree}
    for b in amap.tree:
        doc = json.loads((tmp_path / record["curves"][b.name]).read_text())
        curve = doc["markups"][0]
        assert curve["type"] == "Curve" and curve["coordinateSystem"] == "RAS"
        assert curve["name"] == b.name
        pts = np.array([p["position"] for p in curve["controlPoints"]])
        assert len(pts) == min(len(b.points), MAX_CURVE_POINTS)
        np.testing.assert_allclose(pts[0], b.points[0] * flip)
        np.testing.assert_allclose(pts[-1], b.points[-1] * flip)
    assert json.loads((tmp_path / "slicer.json").read_text())["igtl"]["port"] == 18944


def test_a_map_without_orientation_is_refused(small_map: AirwayMap, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="RAS or LPS"):
        export_slicer(_with_orientation(small_map, None), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_command_writes_the_folder_and_names_a_missing_file(
        small_map: AirwayMap, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    save_map(tmp_path / "map", small_map)
    assert breathvl_main(["map", "export", "--slicer", "--map", str(tmp_path / "map"),
                          "--out", str(tmp_path / "slicer")]) == 0
    assert (tmp_path / "slicer" / "airway.stl").is_file()
    assert "RAS (from LPS)" in capsys.readouterr().out
    (tmp_path / "map" / "centerline.json").unlink()
    assert breathvl_main(["map", "export", "--slicer", "--map", str(tmp_path / "map"),
                          "--out", str(tmp_path / "again")]) == 2
    assert "centerline.json is missing" in capsys.readouterr().err
