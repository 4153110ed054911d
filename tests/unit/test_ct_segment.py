"""Airway segmentation from a CT without learned weights (breathvl.ct.segment; its seed
search, breathvl.ct.trachea_seed) and the synthetic chest CTs it is measured on
(breathvl.ct.synthetic).

Synthetic: phantom seed 0 (one extra generation below the segmental bronchi,
surface at 1 mm), a chest CT around it at 1.5 mm (the real CT's voxel size), built
once for the module. The truth is the voxelized lumen the CT was made from.

Real: the TotalSegmentator example CT (``$BREATHVL_REAL_DATA`` or
``<repo>/../shared/data/real``, read in place, never copied): skipped when absent.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from breathvl.airway.real_sources import real_data_dir
from breathvl.airway.tree import CenterlineTree
from breathvl.ct.segment import SegmentationSettings, segment_airway
from breathvl.ct.synthetic import SyntheticCT, add_emphysema, synthetic_chest_ct
from breathvl.ct.trachea_seed import find_trachea_seed
from breathvl.ct.volume import CTVolume, InvalidCT
from breathvl.sim.phantom import PhantomSettings, generate_phantom_tree
from breathvl.sim.surface import surface_from_tree

SPACING = 1.5
REAL_CT = real_data_dir() / "totalsegmentator-example-ct" / "example_ct.nii.gz"


@pytest.fixture(scope="module")
def phantom() -> tuple[CenterlineTree, trimesh.Trimesh]:
    tree = generate_phantom_tree(0, PhantomSettings(extra_generations=(1, 1)))
    return tree, surface_from_tree(tree, voxel_size=1.0, target_faces=20_000)


@pytest.fixture(scope="module")
def synthetic(phantom: tuple[CenterlineTree, trimesh.Trimesh]) -> SyntheticCT:
    return synthetic_chest_ct(phantom[1], SPACING, seed=0)


@pytest.fixture(scope="module")
def segmented(synthetic: SyntheticCT):
    return segment_airway(synthetic.ct)


def dice(a: np.ndarray, b: np.ndarray) -> float:
    return float(2 * (a & b).sum() / (a.sum() + b.sum()))


def inside_fraction(mask: np.ndarray, ct: CTVolume, points: np.ndarray) -> float:
    ijk = np.rint(ct.to_index(points)).astype(int)
    ok = np.all((ijk >= 0) & (ijk < np.array(ct.shape)), axis=1)
    return float(mask[tuple(ijk[ok].T)].mean()) if ok.any() else 0.0


def below_seed(points: np.ndarray, seed_mm: list[float]) -> np.ndarray:
    return points[points[:, 2] < seed_mm[2] - 2.0]


# ------------------------------------------------------------------- synthetic CT

def test_synthetic_ct_has_air_lung_tissue_and_wall_in_hu(synthetic):
    ct, lumen, lung = synthetic.ct, synthetic.lumen, synthetic.lung
    core = ndimage.binary_erosion(lumen, iterations=2)
    assert np.median(ct.hu[core]) == pytest.approx(-1000, abs=20)
    assert np.median(ct.hu[lung]) == pytest.approx(-850, abs=25)
    assert np.median(ct.hu[0, 0, :]) == pytest.approx(-1000, abs=30)  # air around the body
    tissue = ~lung & ~lumen & (synthetic.wall == 0) & (ct.hu > -500)
    assert np.median(ct.hu[tissue]) == pytest.approx(40, abs=20)
    # a wall where it covers a whole voxel: brighter than the lung around it
    wall_in_lung = (synthetic.wall > 0.9) & ndimage.binary_dilation(lung, iterations=2)
    assert wall_in_lung.sum() > 100
    assert np.median(ct.hu[wall_in_lung]) > -650
    assert ct.orientation == "RAS" and ct.spacing == pytest.approx([SPACING] * 3)


def test_synthetic_ct_is_the_same_for_the_same_seed(phantom, synthetic):
    again = synthetic_chest_ct(phantom[1], SPACING, seed=0)
    assert np.array_equal(again.ct.hu, synthetic.ct.hu)
    assert np.array_equal(again.lumen, synthetic.lumen)


# -------------------------------------------------------------------------- seed

def test_seed_lies_in_the_trachea_lumen_below_its_top(phantom, synthetic):
    tree, _ = phantom
    ijk, report = find_trachea_seed(synthetic.ct)
    assert synthetic.lumen[tuple(ijk)]
    trachea = tree[tree.root]
    world = synthetic.ct.to_world(ijk)[0]
    d = np.linalg.norm(trachea.points - world, axis=1)
    assert d.min() < trachea.radii.min()
    top = trachea.points[:, 2].max()
    assert 0.0 < top - world[2] < 25.0
    assert report["world_mm"] == pytest.approx(world.tolist(), abs=0.01)
    assert report["track"]["length_mm"] > 60.0  # the trachea down to the carina


def test_the_seed_search_and_the_settings_are_importable_from_segment_too():
    from breathvl.ct import segment, segment_settings, trachea_seed

    assert segment.find_trachea_seed is trachea_seed.find_trachea_seed
    assert segment.SeedSettings is trachea_seed.SeedSettings
    assert segment.SegmentationSettings is segment_settings.SegmentationSettings


def test_seed_follows_the_affine_when_the_voxel_axes_are_flipped(synthetic, segmented):
    """Same anatomy, voxels stored with i and k reversed and the world in LPS: the
    affine alone says which way is superior and which is right."""
    ct = synthetic.ct
    n = np.array(ct.shape)
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    flip[:3, 3] = [n[0] - 1, 0, n[2] - 1]  # new index -> old index
    flipped = CTVolume(ct.hu[::-1, :, ::-1].copy(), ct.affine @ flip, "RAS").in_frame("LPS")
    seg = segment_airway(flipped)
    back = seg.mask[::-1, :, ::-1]
    assert dice(back, segmented.mask) > 0.98
    assert seg.report["seed"]["frame"] == "LPS"


# ------------------------------------------------------------------ segmentation

def test_segmentation_matches_the_known_lumen(synthetic, segmented):
    truth, mask = synthetic.lumen, segmented.mask
    assert mask.shape == truth.shape and mask.dtype == bool
    seed_z = segmented.report["seed"]["world_mm"][2]
    z = synthetic.ct.to_world(np.stack([np.zeros(truth.shape[2]), np.zeros(truth.shape[2]),
                                        np.arange(truth.shape[2])], axis=1))[:, 2]
    below = (z < seed_z)[None, None, :]
    # measured 0.92 below the seed (0.89 over the whole lumen); the lost part is
    # the fading small branches and the sub-voxel rim
    assert dice(mask, truth & below) >= 0.85
    assert 0.7 <= mask.sum() / (truth & below).sum() <= 1.1


def test_segmentation_stays_in_the_lumen(synthetic, segmented):
    mask = segmented.mask
    near = ndimage.binary_dilation(synthetic.lumen, iterations=2)
    assert (mask & ~near).sum() / mask.sum() < 0.005
    assert (mask & synthetic.lung).sum() / mask.sum() < 0.02
    assert segmented.report["leaks"]["count"] == 0


def test_segmentation_reaches_the_lobar_and_segmental_bronchi(phantom, synthetic, segmented):
    tree, _ = phantom
    seed_mm = segmented.report["seed"]["world_mm"]
    for b in tree:
        frac = inside_fraction(segmented.mask, synthetic.ct, below_seed(b.points, seed_mm))
        if b.generation <= 2:  # the trachea, main bronchi, RUL, RIB, LUL and LLL
            assert frac > 0.95, b.name
    segmental = [b for b in tree if b.generation == 3]
    reached = [inside_fraction(segmented.mask, synthetic.ct, b.points) > 0.2 for b in segmental]
    assert np.mean(reached) > 0.7


def test_mask_is_one_closed_component(segmented):
    mask = segmented.mask
    _, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    assert n == 1
    assert np.array_equal(ndimage.binary_fill_holes(mask), mask)


def test_report_is_json_ready_and_says_what_was_done(synthetic, segmented):
    r = json.loads(json.dumps(segmented.report))
    assert r["volume_ml"] == pytest.approx(segmented.mask.sum() * synthetic.ct.voxel_volume
                                           / 1000.0, rel=1e-3)
    thr = r["thresholds_hu"]
    assert thr["tried"][0] <= thr["highest_used"] <= thr["tried"][-1]
    assert thr["tried"] == sorted(thr["tried"])
    assert r["wavefronts"]["splits"] >= 3 and r["wavefronts"]["layers"] > 100
    assert set(r["seconds"]) >= {"seed", "growth", "total"}
    assert len(r["seed"]["world_mm"]) == 3 and r["components"] >= 1


def test_a_leak_through_emphysema_is_stopped_and_counted(phantom, synthetic):
    """A ball of -930 HU parenchyma replaces the wall beside the right lower lobe
    bronchus: the lumen's air touches parenchyma that the later thresholds admit."""
    tree, _ = phantom
    b = tree["RLL"]
    p = b.points[len(b.points) // 2]
    axis = (b.points[-1] - b.points[0]) / np.linalg.norm(b.points[-1] - b.points[0])
    side = np.cross(axis, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    radius = 12.0
    centre = p + side * (b.radii.mean() + 0.6 * radius)
    leaky = add_emphysema(synthetic, centre, radius, hu=-930.0, seed=1)
    seg = segment_airway(leaky.ct)
    ijk = np.indices(seg.mask.shape).reshape(3, -1).T
    ball = (np.linalg.norm(leaky.ct.to_world(ijk) - centre, axis=1) <= radius
            ).reshape(seg.mask.shape) & ~synthetic.lumen
    assert ball.sum() * leaky.ct.voxel_volume > 5000.0  # 5 mL of emphysema
    assert (seg.mask & ball).sum() / ball.sum() < 0.03
    leaks = seg.report["leaks"]
    assert leaks["count"] >= 1
    starts = np.array([x["start_mm"] for x in leaks["first"]])
    assert np.linalg.norm(starts - centre, axis=1).min() < radius + 3.0
    near = ndimage.binary_dilation(synthetic.lumen, iterations=2)
    assert (seg.mask & ~near).sum() / seg.mask.sum() < 0.01


def test_a_round_that_takes_the_parenchyma_everywhere_is_undone(synthetic):
    """With the lung as dark as the thresholds go, a round explodes as a whole
    (Mori's global criterion) and is undone."""
    ct = synthetic.ct
    hu = ct.hu.copy()
    lung = synthetic.lung
    hu[lung] = np.where(ndimage.binary_dilation(synthetic.lumen, iterations=4)[lung],
                        -905.0, hu[lung])
    cfg = SegmentationSettings(max_lung_fraction=0.9, explosion_factor=1e9,
                               cross_section_factor=1e9)
    seg = segment_airway(replace(ct, hu=hu), cfg)
    rounds = seg.report["thresholds_hu"]["rounds"]
    assert rounds[-1].get("undone") is True
    assert "more than" in seg.report["stopped"]
    near = ndimage.binary_dilation(synthetic.lumen, iterations=2)
    assert (seg.mask & ~near).sum() / seg.mask.sum() < 0.05


# ------------------------------------------------------------------- not a chest

def _grid(shape: tuple[int, int, int], spacing: float = 2.0) -> np.ndarray:
    a = np.diag([spacing, spacing, spacing, 1.0])
    a[:3, 3] = -0.5 * spacing * np.array(shape)
    return a


def test_a_water_cylinder_is_not_a_chest_ct():
    shape = (80, 80, 60)
    x, y = np.meshgrid(np.arange(80) - 40, np.arange(80) - 40, indexing="ij")
    hu = np.where((x ** 2 + y ** 2 < 35 ** 2)[:, :, None], 0.0, -1000.0) * np.ones(shape)
    ct = CTVolume(hu.astype(np.float32), _grid(shape), "RAS", source="water cylinder")
    with pytest.raises(InvalidCT, match="not a chest CT"):
        find_trachea_seed(ct)
    with pytest.raises(InvalidCT, match="not a chest CT"):
        segment_airway(ct)


def test_all_soft_tissue_is_not_a_chest_ct():
    ct = CTVolume(np.full((40, 40, 40), 40.0, dtype=np.float32), _grid((40, 40, 40)), "LPS")
    with pytest.raises(InvalidCT, match="not a chest CT.*Hounsfield"):
        segment_airway(ct)


def test_lungs_without_an_airway_have_no_trachea(synthetic):
    hu = synthetic.ct.hu.copy()
    hu[ndimage.binary_dilation(synthetic.lumen, iterations=1)] = 40.0
    with pytest.raises(InvalidCT, match="no trachea found"):
        find_trachea_seed(replace(synthetic.ct, hu=hu))


# ---------------------------------------------------------------------- real CT

def _load_nifti_ct(path) -> CTVolume:
    import nibabel as nib

    img = nib.load(str(path))
    return CTVolume(np.asanyarray(img.dataobj).astype(np.float32), img.affine, "RAS",
                    source="nifti " + path.name)


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.skipif(not REAL_CT.is_file(),
                    reason=f"real CT not found at {REAL_CT} (set BREATHVL_REAL_DATA to the "
                           "folder holding totalsegmentator-example-ct/)")
def test_real_thorax_ct_gives_a_named_tree_to_the_lobes():
    from breathvl.airway.build import build_from_volume
    from breathvl.airway.naming import name_tree

    ct = _load_nifti_ct(REAL_CT)
    seg = segment_airway(ct)
    assert 15.0 <= seg.report["volume_ml"] <= 70.0
    # no leak: nothing of the mask is far from air (a leak fills parenchyma, whose
    # median is about -800 HU; the lumen and its rim stay below -500 but for the rim)
    assert np.mean(ct.hu[seg.mask] > -500) < 0.05
    _, tree, report = build_from_volume(ct.airway_volume(seg.mask))
    assert report["tree"]["generations"] >= 3
    named = name_tree(tree, "RAS").tree
    names = set(named.names)
    assert {"Trachea", "RMB", "LMB", "RUL", "RLL", "LUL", "LLL"} <= names
    assert names & {"RIB", "RML"}
    carina_x = named["Trachea"].points[-1][0]
    for n in ("RMB", "RUL", "RLL"):  # RAS: the patient's right is +x
        assert np.median(named[n].points[:, 0]) > carina_x, n
    for n in ("LMB", "LUL", "LLL"):
        assert np.median(named[n].points[:, 0]) < carina_x, n
