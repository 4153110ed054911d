"""Pose and Intrinsics conventions, checked against OpenCV and scipy."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.geometry import Intrinsics, Pose, rotation_angle


def test_quaternion_round_trip_is_wxyz_and_camera_to_world() -> None:
    rot = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    x, y, z, w = rot.as_quat()
    pose = Pose.from_quaternion([1.0, 2.0, 3.0], [w, x, y, z])
    np.testing.assert_allclose(pose.rotation, rot.as_matrix(), atol=1e-12)
    q = pose.quaternion_wxyz
    assert q[0] >= 0
    np.testing.assert_allclose(np.abs(q), np.abs([w, x, y, z]), atol=1e-12)
    # camera-to-world: the camera centre maps to the position
    np.testing.assert_allclose(pose.camera_to_world(np.zeros((1, 3)))[0], [1, 2, 3])
    p = np.array([[0.3, -0.2, 5.0]])
    np.testing.assert_allclose(pose.world_to_camera(pose.camera_to_world(p)), p, atol=1e-12)
    np.testing.assert_allclose(pose.inverse_matrix() @ pose.matrix, np.eye(4), atol=1e-12)


def test_look_at_points_optical_axis_and_keeps_up_hint_up() -> None:
    pose = Pose.look_at([0, 0, 0], [0, 0, -1], [0, 1, 0])
    np.testing.assert_allclose(pose.forward, [0, 0, -1], atol=1e-12)
    # image-down (camera +y) is opposite to the up hint
    np.testing.assert_allclose(pose.rotation[:, 1], [0, -1, 0], atol=1e-12)
    assert np.isclose(np.linalg.det(pose.rotation), 1.0)
    rolled = Pose.look_at([0, 0, 0], [0, 0, -1], [0, 1, 0], roll=np.pi / 2)
    np.testing.assert_allclose(rolled.forward, [0, 0, -1], atol=1e-12)
    assert np.isclose(np.degrees(rotation_angle(pose.rotation, rolled.rotation)), 90.0)


def test_projection_matches_opencv_with_corner_origin() -> None:
    k = Intrinsics(fx=127.0, fy=125.0, cx=100.0, cy=98.0, width=200, height=200,
                   distortion=(-0.2, 0.05, 0.001, -0.002, 0.0))
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50), rng.uniform(4, 20, 50)])
    uv, front = k.project(pts)
    assert front.all()
    cv_uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k.K, np.asarray(k.distortion))
    # OpenCV and this library share the formula; only the pixel origin convention differs,
    # and both put the principal point at (cx, cy), so the numbers agree exactly
    np.testing.assert_allclose(uv, cv_uv.reshape(-1, 2), atol=1e-9)


def test_image_centre_projects_to_principal_point_and_rays_are_pixel_centres() -> None:
    k = Intrinsics.default_bronchoscope()
    uv, _ = k.project(np.array([[0.0, 0.0, 10.0]]))
    np.testing.assert_allclose(uv[0], [100.0, 100.0])
    rays = k.pixel_rays().reshape(200, 200, 3)
    # the ray through pixel (row 0, col 0) hits the pixel centre (0.5, 0.5)
    uv0, _ = k.project(rays[0, 0][None, :])
    np.testing.assert_allclose(uv0[0], [0.5, 0.5], atol=1e-9)


def test_points_behind_camera_are_flagged() -> None:
    k = Intrinsics.default_bronchoscope()
    _, front = k.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert front.tolist() == [False, True]


@pytest.mark.parametrize("kwargs", [dict(width=0), dict(fx=-1.0), dict(distortion=(0.0,))])
def test_bad_intrinsics_are_rejected(kwargs: dict) -> None:
    base = dict(fx=127.0, fy=127.0, cx=100.0, cy=100.0, width=200, height=200)
    base.update(kwargs)
    with pytest.raises(ValueError):
        Intrinsics(**base)


def test_rotation_angles_are_each_rotations_angle() -> None:
    from scipy.spatial.transform import Rotation

    from breathvl.geometry import rotation_angles

    ref = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    turns = [0.0, 0.5, 1.0, np.pi - 1e-9, np.pi]
    rots = np.stack([ref @ Rotation.from_rotvec([0.0, t, 0.0]).as_matrix() for t in turns])
    got = rotation_angles(ref, rots)
    assert got.shape == (5,)
    np.testing.assert_allclose(got, [rotation_angle(ref, r) for r in rots], atol=1e-7)
    np.testing.assert_allclose(got, turns, atol=1e-4)
