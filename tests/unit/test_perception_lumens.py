"""Lumen detection, tracking and naming on frames drawn by hand.

Frames are 240 x 200 (W x H), RGB uint8: a bright pink wall with dark disks. Disks
are drawn exactly: a pixel is inside when its centre (j + 0.5, i + 0.5) is, so the
expected centroids are the disks' centres in corner-origin pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from breathvl.airway.map import VisibleLandmark
from breathvl.errors import BadFrame
from breathvl.perception.lumen_naming import age_factor, assign_branches
from breathvl.perception.lumens import Lumen, LumenDetector
from breathvl.perception.perceive import leaf_lumens

W, H = 240, 200
WALL = (235, 160, 150)


def wall() -> np.ndarray:
    return np.full((H, W, 3), WALL, dtype=np.uint8)


def disk(img: np.ndarray, x: float, y: float, r: float, rgb: tuple[int, int, int]) -> None:
    jj, ii = np.meshgrid(np.arange(img.shape[1]) + 0.5, np.arange(img.shape[0]) + 0.5)
    img[(jj - x) ** 2 + (ii - y) ** 2 <= r * r] = rgb


def bifurcation(dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    """A dark disk (red 110, 0.47 of the wall) holding two darker disks (red 25)."""
    img = wall()
    disk(img, 120 + dx, 100 + dy, 55, (110, 60, 55))
    disk(img, 97 + dx, 96 + dy, 13, (25, 15, 15))
    disk(img, 142 + dx, 106 + dy, 11, (25, 15, 15))
    return img


def lumen(track_id: int, x: float, y: float, age: int = 1) -> Lumen:
    return Lumen(track_id=track_id, x=x, y=y, area=300.0, level=1, parent_id=None,
                 darkness=0.8, age=age)


def test_one_dark_disk_is_one_lumen_at_its_centre() -> None:
    img = wall()
    disk(img, 150.3, 80.7, 20, (40, 25, 25))
    (lu,) = LumenDetector().detect(img)
    assert (lu.x, lu.y) == pytest.approx((150.3, 80.7), abs=0.5)
    assert lu.level == 0 and lu.parent_id is None and lu.age == 1
    assert lu.area == pytest.approx(math.pi * 20 ** 2, rel=0.15)
    assert 0.7 < lu.darkness <= 1.0


def test_dark_disk_with_two_darker_disks_is_a_bifurcation() -> None:
    lumens = LumenDetector().detect(bifurcation())
    top = [lu for lu in lumens if lu.level == 0]
    kids = sorted((lu for lu in lumens if lu.level == 1), key=lambda lu: lu.x)
    assert len(top) == 1 and len(kids) == 2 and len(lumens) == 3
    assert all(k.parent_id == top[0].track_id for k in kids)
    assert (kids[0].x, kids[0].y) == pytest.approx((97, 96), abs=1.5)
    assert (kids[1].x, kids[1].y) == pytest.approx((142, 106), abs=1.5)
    assert top[0].area > kids[0].area + kids[1].area


def test_darker_core_inside_a_dark_region_is_the_same_lumen_at_the_core() -> None:
    img = wall()
    disk(img, 120, 100, 40, (110, 60, 55))
    disk(img, 130, 92, 10, (25, 15, 15))  # the far end, off-centre
    (lu,) = LumenDetector().detect(img)
    assert (lu.x, lu.y) == pytest.approx((130, 92), abs=1.0)
    assert lu.area == pytest.approx(math.pi * 40 ** 2, rel=0.15)  # the outer region


def test_white_ring_of_a_bubble_is_not_a_lumen() -> None:
    img = wall()
    cv2.circle(img, (80, 90), 25, (255, 255, 255), 2, lineType=cv2.LINE_AA)
    cv2.circle(img, (170, 120), 12, (255, 255, 255), 1, lineType=cv2.LINE_AA)
    assert LumenDetector().detect(img) == []


def test_bubble_ring_across_a_lumen_neither_splits_nor_moves_it() -> None:
    img = wall()
    disk(img, 120, 100, 30, (40, 25, 25))
    cv2.circle(img, (110, 95), 18, (255, 255, 255), 2, lineType=cv2.LINE_AA)
    disk(img, 128, 108, 3, (255, 255, 255))  # a specular highlight inside the lumen
    (lu,) = LumenDetector().detect(img)
    assert (lu.x, lu.y) == pytest.approx((120, 100), abs=1.5)


def test_exposure_change_does_not_change_the_lumens() -> None:
    img = bifurcation()
    dim = (img.astype(np.float64) * 0.5).round().astype(np.uint8)
    a = LumenDetector().detect_regions(img)
    b = LumenDetector().detect_regions(dim)
    assert len(a) == len(b) == 3
    for la, lb in zip(a, b, strict=True):
        assert (lb.x, lb.y, lb.level) == pytest.approx((la.x, la.y, la.level), abs=0.5)


def test_large_frame_positions_come_back_in_frame_pixels() -> None:
    big = cv2.resize(bifurcation(), (W * 3, H * 3), interpolation=cv2.INTER_NEAREST)
    kids = sorted((lu for lu in LumenDetector().detect(big) if lu.level == 1),
                  key=lambda lu: lu.x)
    assert [(k.x, k.y) for k in kids] == [pytest.approx((291, 288), abs=4),
                                         pytest.approx((426, 318), abs=4)]


def test_tracking_keeps_ids_when_lumens_move_3_px() -> None:
    det = LumenDetector()
    ids: list[list[int]] = []
    parents: list[list[int | None]] = []
    for k in range(6):
        lumens = det.detect(bifurcation(dx=3.0 * k, dy=-1.0 * k))
        ordered = sorted(lumens, key=lambda lu: (lu.level, lu.x))
        ids.append([lu.track_id for lu in ordered])
        parents.append([lu.parent_id for lu in ordered])
        assert [lu.age for lu in ordered] == [k + 1] * 3
    assert all(row == ids[0] for row in ids) and len(set(ids[0])) == 3
    assert all(p == [None, ids[0][0], ids[0][0]] for p in parents)


def test_tracking_new_id_for_a_jump_and_reset_restarts_ids() -> None:
    det = LumenDetector(max_missed=1)
    img = wall()
    disk(img, 60, 60, 15, (40, 25, 25))
    (a,) = det.detect(img)
    img2 = wall()
    disk(img2, 180, 150, 15, (40, 25, 25))
    (b,) = det.detect(img2)
    assert b.track_id != a.track_id and b.age == 1
    det.reset()
    (c,) = det.detect(img)
    assert c.track_id == 1


def test_bad_frame_is_refused() -> None:
    with pytest.raises(BadFrame):
        LumenDetector().detect(np.zeros((10, 10), dtype=np.uint8))


def test_black_frame_has_no_lumens() -> None:
    assert LumenDetector().detect(np.zeros((H, W, 3), dtype=np.uint8)) == []


def test_assign_branches_one_to_one_and_swapping_candidates_swaps_names() -> None:
    lumens = [lumen(1, 60, 100, age=3), lumen(2, 170, 90, age=3)]
    cands = [VisibleLandmark("RB1", 65, 95, 20.0), VisibleLandmark("RB2", 160, 95, 20.0)]
    got = {d.name: (d.x, d.y) for d in assign_branches(lumens, cands, (W, H))}
    assert got == {"RB1": (60, 100), "RB2": (170, 90)}
    swapped = [VisibleLandmark("RB1", 160, 95, 20.0), VisibleLandmark("RB2", 65, 95, 20.0)]
    got = {d.name: (d.x, d.y) for d in assign_branches(lumens, swapped, (W, H))}
    assert got == {"RB2": (60, 100), "RB1": (170, 90)}
    # both candidates nearest the first lumen: still one name per lumen
    pair = [lumen(1, 60, 100), lumen(2, 120, 100)]
    near = [VisibleLandmark("RB1", 70, 100, 20.0), VisibleLandmark("RB2", 85, 100, 20.0)]
    got = {d.name: d.x for d in assign_branches(pair, near, (W, H))}
    assert got == {"RB1": 60, "RB2": 120}


def test_assign_branches_gates_far_candidates_and_scores_quality() -> None:
    lumens = [lumen(1, 50, 50, age=1)]
    # gate = 0.25 * min(240, 200) = 50 px, sigma = 25 px
    assert assign_branches(lumens, [VisibleLandmark("RB1", 50, 101, 9.0)], (W, H)) == []
    (d,) = assign_branches(lumens, [VisibleLandmark("RB1", 53, 54, 9.0)], (W, H))
    assert d.source == "lumen" and d.name == "RB1"
    assert d.visibility == pytest.approx(math.exp(-25 / (2 * 25 ** 2)) * 0.5)
    assert age_factor(1) == 0.5 and age_factor(3) == 0.875


# -- the real-scope tests on openings: darkness gap, corners --------------------------


def test_an_opening_much_lighter_than_the_darkest_is_wall_shading() -> None:
    img = wall()
    disk(img, 60, 100, 18, (20, 12, 12))  # an opening: nearly black
    disk(img, 180, 100, 18, (105, 60, 55))  # a shadow: dark, but far lighter
    assert len(LumenDetector(min_darkness=0.3).detect_regions(img)) == 2
    (lu,) = LumenDetector(min_darkness=0.3, max_darkness_gap=0.2).detect_regions(img)
    assert (lu.x, lu.y) == pytest.approx((60, 100), abs=1.0)
    assert lu.level == 0 and lu.parent_id is None


def test_a_bifurcation_that_loses_a_branch_is_the_branch_that_is_left() -> None:
    img = bifurcation()
    disk(img, 142, 106, 11, (80, 45, 40))  # the right branch: a shallow dip
    det = LumenDetector(levels=(0.6, 0.45, 0.2, 0.1))
    assert len(det.detect_regions(img)) == 3
    gapped = LumenDetector(levels=(0.6, 0.45, 0.2, 0.1), max_darkness_gap=0.1)
    (lu,) = gapped.detect_regions(img)
    assert (lu.x, lu.y) == pytest.approx((97, 96), abs=1.5)
    assert lu.level == 0 and lu.parent_id is None
    outer = next(r for r in det.detect_regions(img) if r.level == 0)
    assert lu.area == outer.area and lu.darkness == outer.darkness  # the outer region's


def test_an_opening_in_a_frame_corner_is_taken_for_the_vignetted_corner() -> None:
    img = wall()
    disk(img, 4, 196, 22, (20, 12, 12))
    disk(img, 120, 100, 18, (20, 12, 12))
    assert len(LumenDetector().detect_regions(img)) == 2
    (lu,) = LumenDetector(corner_fraction=0.1).detect_regions(img)
    assert (lu.x, lu.y) == pytest.approx((120, 100), abs=1.0)


GEOMETRIC = tuple(0.6 * 0.75 ** k for k in range(9))


def test_a_shallow_dip_beside_an_opening_is_no_branch_with_min_persistence() -> None:
    img = bifurcation()
    disk(img, 142, 106, 11, (95, 55, 50))  # the right "branch": 0.40 of the wall, a dip
    assert len(leaf_lumens(LumenDetector(levels=GEOMETRIC).detect_regions(img))) == 2
    (lu,) = LumenDetector(levels=GEOMETRIC, min_persistence=2).detect_regions(img)
    assert (lu.x, lu.y) == pytest.approx((97, 96), abs=1.5)
    assert lu.level == 0 and lu.parent_id is None


def test_two_deep_openings_in_one_region_stay_a_bifurcation_with_min_persistence() -> None:
    lumens = LumenDetector(levels=GEOMETRIC, min_persistence=2).detect_regions(bifurcation())
    found = sorted((round(lu.x), round(lu.y)) for lu in leaf_lumens(lumens))
    assert found == [(97, 96), (142, 106)]


def test_two_openings_that_part_only_below_the_default_levels() -> None:
    img = wall()
    disk(img, 120, 100, 55, (20, 12, 12))  # a nearly black region (0.085 of the wall)
    disk(img, 97, 96, 13, (4, 2, 2))  # holding two black openings
    disk(img, 142, 106, 11, (4, 2, 2))
    (one,) = LumenDetector().detect_regions(img)  # deepest default level: 0.10
    assert one.level == 0
    real = LumenDetector(levels=GEOMETRIC, min_persistence=2).detect_regions(img)
    assert sorted((round(lu.x), round(lu.y)) for lu in leaf_lumens(real)) == [(97, 96), (142, 106)]


def test_opening_test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="max_darkness_gap"):
        LumenDetector(max_darkness_gap=0.0)
    with pytest.raises(ValueError, match="corner_fraction"):
        LumenDetector(corner_fraction=0.5)
    with pytest.raises(ValueError, match="min_persistence"):
        LumenDetector(min_persistence=0)
