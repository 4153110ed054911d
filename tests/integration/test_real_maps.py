"""The AI Co-Pilot silicone-model airway (3D Slicer VTK surface + 60 VMTK root-to-leaf
centerlines, LPS mm): build the tree, validate it, compute landmarks.

The data is read in place (never copied): ``$BREATHVL_REAL_DATA`` or
``<repo>/../shared/data/real``. Skipped when absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from breathvl.airway import io
from breathvl.airway.landmarks import compute_landmarks
from breathvl.airway.map import AirwayMap
from breathvl.airway.polylines import map_from_polylines, read_polyline_obj, tree_from_polylines
from breathvl.airway.validation import validate_map

REAL = Path(os.environ.get("BREATHVL_REAL_DATA")
            or Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real")
CASE = REAL / "ai-copilot-siliconmodel3"
MESH = CASE / "AirwayModel_Peach_siliconmodel3.vtk"

pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(not MESH.is_file(),
                       reason=f"real data not found at {CASE} (set BREATHVL_REAL_DATA to the "
                              "folder holding ai-copilot-siliconmodel3/)"),
]


@pytest.fixture(scope="module")
def polylines() -> list[np.ndarray]:
    return [read_polyline_obj(p) for p in sorted((CASE / "centerlines").glob("*.obj"))]


@pytest.fixture(scope="module")
def real_map(polylines) -> AirwayMap:
    mesh = io.read_mesh(MESH)
    return AirwayMap(mesh, tree_from_polylines(polylines, mesh, "LPS"), {"mesh": str(MESH)})


def test_mesh_is_a_sound_surface(real_map):
    assert real_map.mesh.is_watertight and real_map.mesh.volume > 0


def test_tree_has_one_root_and_one_leaf_per_path(real_map, polylines):
    tree = real_map.tree
    assert len(polylines) == 60
    leaves = [b for b in tree if not b.children]
    assert tree.root == "B" and tree["B"].parent is None
    assert abs(len(leaves) - 60) <= 3  # spurs under 3 mm may be dropped
    # every path's distal end is near a leaf end
    ends = np.stack([b.points[-1] for b in leaves])
    d = np.linalg.norm(np.stack([p[-1] if np.linalg.norm(p[0] - polylines[0][0]) < 1 else p[0]
                                 for p in polylines])[:, None] - ends[None], axis=2).min(axis=1)
    assert np.mean(d < 1.0) >= 0.95


def test_real_map_validates_with_centerline_inside(real_map):
    validate_map(real_map)  # raises on any problem
    inside = real_map.contains(np.concatenate([b.points for b in real_map.tree]))
    assert inside.mean() > 0.95
    radii = np.concatenate([b.radii for b in real_map.tree])
    assert 0.3 < np.median(radii) < 10.0


def test_landmarks_are_on_their_branches(real_map):
    tree = compute_landmarks(real_map)
    for b in tree:
        assert tree.closest_on_branch(b.landmark[None], b.name).distance[0] < 1e-6


def test_cli_from_polylines_writes_a_loadable_map(tmp_path):
    files = sorted((CASE / "centerlines").glob("*.obj"))
    amap = map_from_polylines(MESH, files, tmp_path, "LPS")
    back = io.read_centerline(tmp_path / "centerline.json")
    assert back.names == amap.tree.names and all(b.landmark is not None for b in back)
    io.load_map(tmp_path / "airway.ply", tmp_path / "centerline.json")
