"""The roll from the lumens (breathvl.tracking.lumen_roll) on hand-placed points.

A camera rolled by θ about its optical axis (``R · Rz(θ)``) sees every point turned
by −θ about the principal point; so lumens at angles ``b_i − θ`` against branches at
``b_i`` say the pose needs a roll of θ. The search runs on 72 rolls (5° apart): the
fit is the grid roll nearest θ, at most 2.5° off.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap, VisibleLandmark
from breathvl.geometry import Intrinsics, Pose, rotation_angle
from breathvl.perception.lumens import Lumen
from breathvl.tracking.lumen_roll import fit_roll

K = Intrinsics.default_bronchoscope()  # 200 x 200, principal point (100, 100)
HALF_STEP = np.pi / 72  # half of the 5° grid
BRANCH_ANGLES = (0.3, 2.0, 4.1)  # unevenly spaced: one roll lines them up


def _lumen(i: int, x: float, y: float, parent: int | None = None) -> Lumen:
    return Lumen(track_id=i, x=x, y=y, area=50.0, level=0 if parent is None else 1,
                 parent_id=parent, darkness=0.8, age=3)


def _at(angle: float, radius: float = 50.0) -> tuple[float, float]:
    return K.cx + radius * np.cos(angle), K.cy + radius * np.sin(angle)


def _lumens(angles: tuple[float, ...] | list[float], radius: float = 50.0) -> list[Lumen]:
    return [_lumen(i, *_at(a, radius)) for i, a in enumerate(angles)]


def _branches(angles: tuple[float, ...] | list[float],
              radius: float = 50.0) -> list[VisibleLandmark]:
    return [VisibleLandmark(f"B{i}", *_at(a, radius), distance=20.0)
            for i, a in enumerate(angles)]


def _wrapped(a: float) -> float:
    return float(np.angle(np.exp(1j * a)))


@pytest.mark.parametrize("theta", [0.0, 0.4, -0.7, 1.9, 2.8, -2.5])  # 1.9, 2.8 rad > 90°
def test_fit_roll_recovers_the_roll_of_turned_lumens(theta: float) -> None:
    lumens = _lumens([b - theta for b in BRANCH_ANGLES])
    fit = fit_roll(lumens, _branches(BRANCH_ANGLES), K)
    assert fit is not None
    assert abs(_wrapped(fit.roll - theta)) <= HALF_STEP + 1e-9
    assert -np.pi < fit.roll <= np.pi
    assert fit.matched == 3
    # every pair is off by the same grid error: the residual is that error
    assert fit.residual == pytest.approx(abs(_wrapped(fit.roll - theta)), abs=1e-9)


def test_the_rolled_pose_projects_the_branches_onto_the_lumens() -> None:
    theta = 2.2  # beyond 90°
    unrolled = Pose.look_at(np.array([3.0, -2.0, 10.0]), np.array([0.2, 0.1, -1.0]),
                            np.array([0.0, -1.0, 0.0]))
    true = Pose(unrolled.rotation @ Rotation.from_rotvec([0.0, 0.0, theta]).as_matrix(),
                unrolled.position)
    # three branch points in front of the camera (camera frame of the unrolled pose)
    world = unrolled.camera_to_world(np.array([[6.0, 1.0, 20.0], [-4.0, 5.0, 25.0],
                                               [-1.0, -7.0, 22.0]]))
    seen, front = K.project(true.world_to_camera(world))
    expected, front_b = K.project(unrolled.world_to_camera(world))
    assert front.all() and front_b.all()
    lumens = [_lumen(i, x, y) for i, (x, y) in enumerate(seen)]
    branches = [VisibleLandmark(f"B{i}", x, y, 20.0) for i, (x, y) in enumerate(expected)]
    fit = fit_roll(lumens, branches, K)
    assert fit is not None
    corrected = fit.apply(unrolled)
    np.testing.assert_array_equal(corrected.position, unrolled.position)
    assert rotation_angle(corrected.rotation, true.rotation) <= HALF_STEP + 1e-9
    # and the branches now project where the lumens are, within the grid's error
    reproj, _ = K.project(corrected.world_to_camera(world))
    radius = np.linalg.norm(seen - [K.cx, K.cy], axis=1)
    assert np.all(np.linalg.norm(reproj - seen, axis=1) <= radius * HALF_STEP * 1.01)


def test_fewer_than_two_lumens_or_branches_give_none() -> None:
    assert fit_roll(_lumens([0.3]), _branches(BRANCH_ANGLES), K) is None
    assert fit_roll(_lumens(BRANCH_ANGLES), _branches([0.3]), K) is None
    assert fit_roll([], [], K) is None
    assert fit_roll(_lumens([0.3, 2.0]), _branches([0.3, 2.0]), K) is not None


def test_lumens_that_contain_other_lumens_are_ignored() -> None:
    theta = 0.6
    leaves = _lumens([b - theta for b in BRANCH_ANGLES[:2]])
    # an enclosing lumen (the parent of both leaves) at a misleading angle
    parent = _lumen(7, *_at(-1.0, 30.0))
    children = [Lumen(lm.track_id, lm.x, lm.y, lm.area, 1, 7, lm.darkness, lm.age)
                for lm in leaves]
    branches = _branches(BRANCH_ANGLES[:2])
    alone = fit_roll(children, branches, K)
    with_parent = fit_roll([parent, *children], branches, K)
    assert alone is not None and with_parent is not None
    assert with_parent == alone
    assert with_parent.matched == 2
    # one leaf and its parent: a single opening, no fit
    assert fit_roll([parent, children[0]], branches, K) is None


def test_points_within_the_central_radius_are_ignored() -> None:
    theta = -0.4
    r_min = 0.06 * 200  # 12 px
    lumens = _lumens([b - theta for b in BRANCH_ANGLES])
    branches = _branches(BRANCH_ANGLES)
    reference = fit_roll(lumens, branches, K)
    assert reference is not None
    # a lumen straight ahead (5 px off centre) has no direction: it changes nothing
    central = _lumen(9, K.cx + 5.0, K.cy - 2.0)
    assert fit_roll([*lumens, central], branches, K) == reference
    # a branch just inside the radius neither
    inner = VisibleLandmark("inner", K.cx + r_min - 0.5, K.cy, 30.0)
    assert fit_roll(lumens, [*branches, inner], K) == reference
    # one lumen outside and one inside: fewer than two count
    assert fit_roll([lumens[0], central], branches, K) is None


def test_the_navigators_candidate_is_the_pose_rolled_as_the_childrens_lumens_say(
        small_map: AirwayMap) -> None:
    from breathvl.tracking.lumen_roll import roll_from_lumens

    k = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
    # the Y airway with a landmark a quarter of the way down each main bronchus, the
    # left one off its axis: two children opposite each other would say a roll only
    # up to a half turn
    tree = small_map.tree.with_landmarks({"RMB": np.array([3.75, 0.0, -5.0]),
                                          "LMB": np.array([-3.75, 1.5, -5.0])})
    amap = AirwayMap(small_map.mesh, tree, {"source": "tests/conftest.py"})
    # mid-trachea, looking down it at both main bronchi
    pose = Pose.look_at(np.array([0.0, 0.0, 20.0]), np.array([0.0, 0.0, -1.0]),
                        np.array([0.0, -1.0, 0.0]))
    children = amap.visible_branches(pose, k, exclude={"Trachea"})
    assert len(children) == 2
    theta = 0.6
    # a camera rolled by theta sees the children turned by -theta about (cx, cy)
    turn = np.array([[np.cos(-theta), -np.sin(-theta)], [np.sin(-theta), np.cos(-theta)]])
    seen = [turn @ np.array([v.x - k.cx, v.y - k.cy]) + np.array([k.cx, k.cy])
            for v in children]
    lumens = [_lumen(i, float(x), float(y)) for i, (x, y) in enumerate(seen)]
    rolled = roll_from_lumens(amap, k, pose, lumens, max_residual=0.2, min_roll=0.17)
    assert rolled is not None
    np.testing.assert_allclose(rolled.position, pose.position)
    assert rotation_angle(pose.rotation, rolled.rotation) == pytest.approx(theta, abs=HALF_STEP)
    # lumens that agree with the pose already give no candidate
    agree = [_lumen(i, v.x, v.y) for i, v in enumerate(children)]
    assert roll_from_lumens(amap, k, pose, agree, max_residual=0.2, min_roll=0.17) is None
