"""Maps built from a surface or a segmentation alone, against the truth.

Phantom (seed 3, generated once for the module): its mesh is voxelized and the tree
rebuilt without looking at the true tree; each true branch is then matched to the
rebuilt branch nearest the middle part of its centerline (majority of 11 samples,
``CenterlineTree.nearest_branch``), and topology, bifurcation points and radii are
compared. Real data (``$BREATHVL_REAL_DATA`` or ``<repo>/../shared/data/real``,
read in place): one LIDC mask; skipped when absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import trimesh

from breathvl.airway.anatomy import NOMINAL_TREE
from breathvl.airway.build import build_from_mesh, build_from_segmentation
from breathvl.airway.io import load_map, save_map
from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import CenterlineTree
from breathvl.airway.validation import check_mesh
from breathvl.errors import InvalidAirwayMap
from breathvl.sim.phantom import generate_phantom

SEED = 3
REAL = Path(os.environ.get("BREATHVL_REAL_DATA")
            or Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real")
LIDC1 = REAL / "med-mpd-lidc" / "Patient1" / "bronchialTree.nii.gz"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def phantom() -> AirwayMap:
    return generate_phantom(SEED)


@pytest.fixture(scope="module")
def rebuilt(phantom: AirwayMap) -> tuple[trimesh.Trimesh, CenterlineTree, dict]:
    # 0.5 mm (auto_spacing would take 0.41 mm here: twice the voxels, same tree)
    return build_from_mesh(phantom.mesh, orientation="RAS", spacing=0.5)


def match(truth: CenterlineTree, tree: CenterlineTree) -> dict[str, str]:
    """True branch name -> rebuilt branch name nearest its middle part (the part
    outside the parent's and the children's lumen at the bifurcations)."""
    out = {}
    for b in truth:
        s = b.arclength
        r0 = truth[b.parent].radii[-1] if b.parent else 0.0
        r1 = max(truth[c].radii[0] for c in b.children) if b.children else 0.0
        a, z = min(r0, 0.4 * s[-1]), s[-1] - min(r1, 0.4 * s[-1])
        t = np.linspace(a, z, 11)
        q = np.stack([np.interp(t, s, b.points[:, k]) for k in range(3)], axis=1)
        names, _ = tree.nearest_branch(q)
        values, counts = np.unique(names, return_counts=True)
        out[b.name] = str(values[np.argmax(counts)])
    return out


def test_rebuilt_tree_has_the_true_topology_down_to_the_segmental_level(phantom, rebuilt):
    _, tree, _ = rebuilt
    truth = phantom.tree
    m = match(truth, tree)
    taken: dict[str, list[str]] = {}
    for true_name, name in m.items():
        taken.setdefault(name, []).append(true_name)

    def good(b) -> bool:
        one_to_one = taken[m[b.name]] == [b.name]
        parent_ok = (b.parent is None and tree[m[b.name]].parent is None) or (
            b.parent is not None and tree[m[b.name]].parent == m[b.parent])
        return one_to_one and parent_ok

    down_to_gen3 = [b for b in truth if b.generation <= 3]
    segmental = [truth[nb.name] for nb in NOMINAL_TREE]  # down to RB1..LB10
    assert len(down_to_gen3) == 19 and len(segmental) == len(NOMINAL_TREE)
    assert np.mean([good(b) for b in down_to_gen3]) >= 0.95
    assert np.mean([good(b) for b in segmental]) >= 0.95
    assert m[truth.root] == tree.root


def test_rebuilt_bifurcations_and_radii_are_close_to_the_truth(phantom, rebuilt):
    _, tree, _ = rebuilt
    truth = phantom.tree
    m = match(truth, tree)
    segmental = [truth[nb.name] for nb in NOMINAL_TREE]
    # bifurcation = a branch's last point, where its children start
    err = np.array([np.linalg.norm(tree[m[b.name]].points[-1] - b.points[-1])
                    for b in segmental if b.children])
    assert np.mean(err <= 2.0) >= 0.9 and err.max() <= 3.0
    assert np.median(err) <= 1.0
    ratio = np.array([np.median(tree[m[b.name]].radii) / np.median(b.radii)
                      for b in segmental])
    assert np.mean(np.abs(ratio - 1.0) <= 0.3) >= 0.95
    # the trachea starts at the true upper end
    np.testing.assert_allclose(tree[tree.root].points[0], truth[truth.root].points[0],
                               atol=2.0)


def test_rebuilt_mesh_is_a_sound_map_surface(phantom, rebuilt, tmp_path):
    mesh, tree, report = rebuilt
    assert check_mesh(mesh) == []
    assert mesh.is_watertight and mesh.volume > 0
    assert len(mesh.faces) <= 120_000
    assert mesh.volume == pytest.approx(phantom.mesh.volume, rel=0.08)
    assert tree.orientation == "RAS"
    assert all(b.landmark is not None for b in tree)
    for b in tree:
        for c in b.children:
            assert np.array_equal(tree[c].points[0], b.points[-1])
    # the written map reads back (the pipeline validated it: validate_map)
    save_map(tmp_path, AirwayMap(mesh, tree))
    back = load_map(tmp_path / "airway.ply", tmp_path / "centerline.json", validate=False)
    assert back.tree.names == tree.names and len(back.mesh.faces) == len(mesh.faces)
    assert report["tree"]["branches"] == len(tree)
    assert set(report["seconds"]) >= {"voxelize", "clean", "centerline", "surface", "total"}


def test_a_mesh_in_metres_is_refused_with_the_scale_to_use(phantom):
    with pytest.raises(InvalidAirwayMap) as e:
        build_from_mesh(phantom.mesh, scale=0.001, spacing=0.0005)
    assert any("--scale 1000" in p for p in e.value.problems), e.value.problems


@pytest.mark.realdata
@pytest.mark.skipif(not LIDC1.is_file(),
                    reason=f"real data not found at {LIDC1.parent} (set BREATHVL_REAL_DATA to "
                           "the folder holding med-mpd-lidc/)")
def test_lidc_mask_builds_a_valid_ras_map_rooted_at_the_trachea_top():
    mesh, tree, report = build_from_segmentation(LIDC1)
    assert tree.orientation == "RAS"
    assert report["grid"]["axcodes"] == ["R", "A", "S"]
    assert check_mesh(mesh) == []
    # SOURCES.md: 27 terminal branches (its pruning), max generation 7
    leaves = [b for b in tree if not b.children]
    assert 20 <= len(leaves) <= 45 and 5 <= report["tree"]["generations"] <= 10
    assert 10.0 <= report["tree"]["trachea_width"] <= 25.0
    # the root is the most superior end of the tree, at the top of the mask
    top = max(b.points[-1][2] for b in leaves)
    root_start = tree[tree.root].points[0]
    assert root_start[2] > top
    img = nib.load(str(LIDC1))
    ijk = np.argwhere(np.asanyarray(img.dataobj) != 0)
    z_top = (ijk @ img.affine[:3, :3].T + img.affine[:3, 3])[:, 2].max()
    assert 0.0 < z_top - root_start[2] < 15.0
