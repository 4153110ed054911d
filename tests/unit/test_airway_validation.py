"""Map checks, the offered repair, tree errors surfacing through io, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from breathvl import cli
from breathvl.airway import io
from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.airway.validation import (
    MeshProblemKind,
    check_mesh,
    find_mesh_problems,
    repair_mesh,
    validate_map,
)
from breathvl.errors import InvalidAirwayMap


def _drop_faces(mesh, idx):
    keep = np.ones(len(mesh.faces), dtype=bool)
    keep[idx] = False
    mesh.update_faces(keep)
    return mesh


def test_sound_map_has_no_problems(small_map):
    validate_map(small_map)


def test_hole_is_reported_with_edge_count_and_a_watertight_repair_is_offered(small_map):
    _drop_faces(small_map.mesh, [100])  # one triangle removed: 3 open edges
    amap = AirwayMap(small_map.mesh, small_map.tree, {"mesh": "in.ply"})
    with pytest.raises(InvalidAirwayMap) as e:
        validate_map(amap)
    assert any("mesh has 3 open edges" in p for p in e.value.problems)
    assert "breathvl map repair --mesh in.ply --out OUT" in str(e.value)
    assert e.value.repaired is not None and e.value.repaired.is_watertight
    assert e.value.repaired.volume > 0
    assert not amap.mesh.is_watertight  # never applied silently


def test_many_holes_are_filled(small_mesh):
    _drop_faces(small_mesh, np.arange(0, len(small_mesh.faces), 500))
    assert "open edges" in check_mesh(small_mesh)[0]
    fixed = repair_mesh(small_mesh)
    assert check_mesh(fixed) == [] and fixed.is_watertight


def test_inverted_faces_are_reported_and_repaired(small_map):
    small_map.mesh.invert()
    with pytest.raises(InvalidAirwayMap, match="inverted") as e:
        validate_map(small_map)
    assert e.value.repaired is not None and e.value.repaired.volume > 0


def test_mesh_in_metres_says_scale_by_1000_and_offers_no_silent_repair(small_map):
    mesh = small_map.mesh.copy()
    mesh.apply_scale(0.001)
    tree = CenterlineTree([Branch(b.name, b.parent, b.children, b.generation,
                                  b.points * 0.001, b.radii * 0.001) for b in small_map.tree])
    with pytest.raises(InvalidAirwayMap, match=r"looks like metres: scale by 1000 \(--scale"
                       ) as e:
        validate_map(AirwayMap(mesh, tree))
    assert e.value.repaired is None
    assert check_mesh(repair_mesh(mesh, scale=1000.0)) == []


def test_mesh_problems_carry_their_kind_beside_the_message(small_mesh):
    holed = _drop_faces(small_mesh.copy(), [100])
    holed.apply_scale(0.001)  # and in metres
    found = find_mesh_problems(holed)
    assert [p.kind for p in found] == [MeshProblemKind.OPEN_EDGES,
                                       MeshProblemKind.UNITS_LOOK_LIKE_METRES]
    assert [p.message for p in found] == check_mesh(holed)
    assert "3 open edges" in found[0].message and "looks like metres" in found[1].message


def test_two_components_are_reported(small_mesh):
    other = small_mesh.copy()
    other.apply_translation([100.0, 0, 0])
    both = type(small_mesh)(np.concatenate([small_mesh.vertices, other.vertices]),
                            np.concatenate([small_mesh.faces, other.faces + len(small_mesh.vertices)]))
    problems = check_mesh(both)
    assert any("2 connected components" in p for p in problems)
    assert len(repair_mesh(both).faces) == len(small_mesh.faces)


def test_branch_outside_the_mesh_is_named(small_map):
    bad = [b if b.name != "LMB" else Branch(b.name, b.parent, b.children, b.generation,
                                           b.points + [0.0, 30.0, 0.0], b.radii)
           for b in small_map.tree]
    # LMB shifted 30 mm sideways: every point outside the lumen, still inside the box
    amap = AirwayMap(small_map.mesh, _relink(bad))
    with pytest.raises(InvalidAirwayMap) as e:
        validate_map(amap)
    problems = e.value.problems
    assert len(problems) == 1
    assert "1 of 3 branches" in problems[0] and "LMB (100 %)" in problems[0]


def _relink(branches):
    return CenterlineTree(branches, orientation="LPS")


def test_centerline_in_another_frame_is_far_from_the_mesh(small_map):
    far = [Branch(b.name, b.parent, b.children, b.generation, b.points + 500.0, b.radii)
           for b in small_map.tree]
    with pytest.raises(InvalidAirwayMap) as e:
        validate_map(AirwayMap(small_map.mesh, _relink(far)))
    problems = e.value.problems
    assert len(problems) == 1 and "far from the mesh" in problems[0]
    assert "100 %" in problems[0]


def _doc(branches):
    return {"version": 1, "units": "mm", "orientation": None, "branches": branches}


def _b(name, parent, children, gen=0):
    return {"name": name, "parent": parent, "children": children, "generation": gen,
            "points": [[0, 0, gen], [0, 0, gen + 1]], "radii": [1, 1]}


def test_duplicate_names_surface_through_tree_from_dict():
    doc = _doc([_b("T", None, ["X"]), _b("X", "T", [], 1), _b("X", "T", [], 1)])
    with pytest.raises(InvalidAirwayMap, match="duplicate branch names: X"):
        io.tree_from_dict(doc)


def test_cycle_surfaces_through_load_map(tmp_path, small_mesh):
    # T is the root; A and B point at each other and are not reachable from it
    doc = _doc([_b("T", None, []), _b("A", "B", ["B"], 1), _b("B", "A", ["A"], 1)])
    (tmp_path / "c.json").write_text(json.dumps(doc))
    io.write_mesh(tmp_path / "m.ply", small_mesh)
    with pytest.raises(InvalidAirwayMap, match="cycle"):
        io.load_map(tmp_path / "m.ply", tmp_path / "c.json")


def test_schema_error_names_the_field():
    doc = _doc([_b("T", None, [])])
    doc["branches"][0]["points"] = [[0, 0, 0]]
    with pytest.raises(InvalidAirwayMap, match="branches.0.points"):
        io.tree_from_dict(doc)


def test_cli_check_exit_codes_and_one_problem_per_line(tmp_path, small_map, capsys):
    io.save_map(tmp_path, small_map)
    mesh, cl = str(tmp_path / "airway.ply"), str(tmp_path / "centerline.json")
    assert cli.main(["map", "check", "--mesh", mesh, "--centerline", cl]) == 0
    holed = _drop_faces(small_map.mesh.copy(), [5])
    holed.invert()
    io.write_mesh(tmp_path / "bad.ply", holed)
    capsys.readouterr()
    code = cli.main(["map", "check", "--mesh", str(tmp_path / "bad.ply"), "--centerline", cl])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 2
    assert any("3 open edges" in line for line in out)
    assert cli.main(["map", "repair", "--mesh", str(tmp_path / "bad.ply"),
                     "--out", str(tmp_path / "fixed.ply")]) == 0
    assert "fixed: mesh has 3 open edges" in capsys.readouterr().out
    assert cli.main(["map", "check", "--mesh", str(tmp_path / "fixed.ply"),
                     "--centerline", cl]) == 0
