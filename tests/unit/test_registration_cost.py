"""FAM cost terms against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import LandmarkDetection
from breathvl.registration.cost import centerline_term, depth_term, landmark_term
from breathvl.registration.optimizer import poses_from_params


def test_depth_term_is_zero_for_same_shape_at_any_scale() -> None:
    rng = np.random.default_rng(0)
    z = rng.uniform(2.0, 50.0, (8, 8))
    out = depth_term(z, np.stack([z, 3.7 * z]))
    np.testing.assert_allclose(out, [0.0, 0.0], atol=1e-12)


def test_depth_term_is_two_for_inverted_log_depth_and_one_for_flat() -> None:
    rng = np.random.default_rng(1)
    z = rng.uniform(2.0, 50.0, (8, 8))
    inverted = 1.0 / z  # log(1/z) = -log z: NCC = -1
    flat = np.full_like(z, 5.0)
    out = depth_term(z, np.stack([inverted, flat]))
    np.testing.assert_allclose(out, [2.0, 1.0], atol=1e-12)


def test_landmark_term_normalizes_pixel_distance_by_min_image_side() -> None:
    k = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80)
    # identity pose: camera at origin looking along +z; (0, 0, 10) projects to (50, 40)
    rot = np.eye(3)[None]
    pos = np.zeros((1, 3))
    det = [LandmarkDetection("RMB", 50.0 + 24.0, 40.0, 1.0), LandmarkDetection("LMB", 50.0, 40.0, 1.0)]
    pts = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0]])
    out = landmark_term(rot, pos, k, det, pts)
    assert out[0] == pytest.approx((24.0 / 80.0 + 0.0) / 2)


def test_landmark_term_penalizes_points_behind_the_camera_and_is_zero_without_detections() -> None:
    k = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=50.0, width=100, height=100)
    rot, pos = np.eye(3)[None], np.zeros((1, 3))
    det = [LandmarkDetection("RMB", 50.0, 50.0, 1.0)]
    assert landmark_term(rot, pos, k, det, np.array([[0.0, 0.0, -10.0]]),
                         behind_penalty=0.7)[0] == pytest.approx(0.7)
    assert landmark_term(rot, pos, k, [], np.zeros((0, 3)))[0] == 0.0


def _straight_tree(radius: float) -> CenterlineTree:
    pts = np.stack([np.zeros(11), np.zeros(11), np.linspace(0.0, 100.0, 11)], axis=1)
    return CenterlineTree([Branch("Trachea", None, (), 0, pts, np.full(11, radius))])


def test_centerline_term_hand_worked() -> None:
    tree = _straight_tree(radius=2.0)  # sigma_d = 1 mm
    on_axis = Pose.look_at(np.array([0.0, 0.0, 50.0]), np.array([0.0, 0.0, 1.0]),
                           np.array([0.0, 1.0, 0.0]))
    offset = Pose(on_axis.rotation, np.array([1.0, 0.0, 50.0]))  # d = sigma: 0.5
    # tilted by pi/6 about the camera's x axis: phi = sigma_angle: 0.5
    tilt = np.array([0.0, 0.0, 0.0, np.pi / 6, 0.0, 0.0])
    rot_t, pos_t = poses_from_params(on_axis, tilt[None])
    rot = np.stack([on_axis.rotation, offset.rotation, rot_t[0]])
    pos = np.stack([on_axis.position, offset.position, pos_t[0]])
    np.testing.assert_allclose(centerline_term(rot, pos, tree), [0.0, 0.5, 0.5], atol=1e-9)


def test_poses_from_params_moves_along_the_camera_axes() -> None:
    start = Pose.look_at(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0]),
                         np.array([0.0, 0.0, 1.0]))
    rot, pos = poses_from_params(start, np.array([[0.0, 0.0, 5.0, 0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(pos[0], [6.0, 2.0, 3.0], atol=1e-12)  # 5 mm forward = +x
    np.testing.assert_allclose(rot[0], start.rotation, atol=1e-12)
