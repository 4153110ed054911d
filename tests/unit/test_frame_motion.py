"""Frame-to-frame motion from the images (breathvl.perception.frame_motion).

The expected values come from how the test frames are made: OpenCV's own rotation
and scaling of an image about the principal point (``cv2.getRotationMatrix2D``:
a positive angle turns the content counter-clockwise on the screen), and frames
rendered through the Y airway at two poses whose relative rotation is known.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics, Pose, rotation_angle
from breathvl.perception.frame_motion import (
    FrameMotionEstimator,
    FrameMotionSettings,
    estimate_frame_motion,
    swing_twist,
)

K = Intrinsics.default_bronchoscope()  # 200 x 200, fx = 127, principal point (100, 100)
CENTRE_CV = (K.cx - 0.5, K.cy - 0.5)  # the principal point where OpenCV puts pixel centres


def texture(seed: int = 3, size: int = 200) -> np.ndarray:
    """A mucosa-like RGB frame: pink, smooth mottling and thin dark red vessels."""
    rng = np.random.default_rng(seed)
    mottle = cv2.GaussianBlur(rng.normal(0.0, 1.0, (size, size)).astype(np.float32), (0, 0), 6)
    mottle /= np.abs(mottle).max()
    img = np.empty((size, size, 3), dtype=np.float32)
    img[..., 0] = 200 + 25 * mottle
    img[..., 1] = 130 + 25 * mottle
    img[..., 2] = 120 + 20 * mottle
    vessels = np.zeros((size, size), dtype=np.uint8)
    for _ in range(40):
        pts = np.cumsum(rng.normal(0.0, 9.0, (8, 2)), axis=0) + rng.uniform(0, size, 2)
        cv2.polylines(vessels, [pts.astype(np.int32)], False, 255, 2, cv2.LINE_AA)
    v = cv2.GaussianBlur(vessels.astype(np.float32) / 255.0, (0, 0), 0.8)[..., None]
    img = img * (1 - 0.45 * v) + np.array([150.0, 40.0, 50.0]) * 0.45 * v
    return np.clip(img, 0, 255).astype(np.uint8)


def turned(img: np.ndarray, degrees_ccw: float, scale: float = 1.0) -> np.ndarray:
    m = cv2.getRotationMatrix2D(CENTRE_CV, degrees_ccw, scale)
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("roll_deg", [4.0, -4.0, 1.5, -9.0])
def test_a_frame_turned_about_the_principal_point_gives_that_roll(roll_deg: float) -> None:
    # a camera rolled by +roll about its optical axis (x towards y) sees the scene
    # turn counter-clockwise on the screen by the same angle
    prev = texture()
    m = estimate_frame_motion(prev, turned(prev, roll_deg), K)
    assert m is not None
    assert abs(np.degrees(m.roll_rad) - roll_deg) < 0.3
    assert np.degrees(m.heading_rad) < 0.3
    expected = Rotation.from_rotvec([0.0, 0.0, np.radians(roll_deg)]).as_matrix()
    assert np.degrees(rotation_angle(m.rotation, expected)) < 0.4
    assert m.inliers >= 30 and 0.0 < m.quality <= 1.0


def test_grey_frames_give_the_same_roll() -> None:
    prev = cv2.cvtColor(texture(5), cv2.COLOR_RGB2GRAY)
    m = estimate_frame_motion(prev, turned(prev, -3.0), K)
    assert m is not None and abs(np.degrees(m.roll_rad) + 3.0) < 0.3


@pytest.mark.parametrize(("scale", "advance_mm"), [(1.05, 1.0), (1 / 1.05, -20.0 / 21.0)])
def test_a_zoom_with_a_depth_map_gives_the_advance_and_its_sign(scale: float,
                                                                advance_mm: float) -> None:
    # a wall 20 mm away (z-depth of the current frame): moving forward by a makes the
    # image grow about the principal point by (20 + a) / 20
    prev = texture(7)
    depth = np.full((K.height, K.width), 20.0, dtype=np.float32)
    m = estimate_frame_motion(prev, turned(prev, 0.0, scale), K, depth=depth)
    assert m is not None
    assert m.advance_mm is not None and m.translation_mm is not None
    assert m.advance_mm == pytest.approx(advance_mm, rel=0.15)
    assert np.hypot(*m.translation_mm[:2]) < 0.15 * abs(advance_mm)
    assert m.direction is not None and m.direction[2] * np.sign(advance_mm) > 0.95
    assert abs(np.degrees(m.roll_rad)) < 0.3
    assert estimate_frame_motion(prev, turned(prev, 0.0, scale), K).advance_mm is None


@pytest.mark.parametrize("kind", ["black", "flat", "saturated"])
def test_a_frame_without_texture_gives_no_estimate(kind: str) -> None:
    value = {"black": 0, "flat": 150, "saturated": 255}[kind]
    blank = np.full((K.height, K.width, 3), value, dtype=np.uint8)
    good = texture(9)
    assert estimate_frame_motion(good, blank, K) is None
    assert estimate_frame_motion(blank, good, K) is None


def test_the_estimator_goes_on_after_a_blank_frame_and_after_a_reset() -> None:
    a = texture(11)
    est = FrameMotionEstimator(K)
    assert est.update(a) is None  # the first frame has no pair
    assert est.update(np.zeros_like(a)) is None
    assert est.update(a) is None  # its previous frame was blank
    m = est.update(turned(a, 2.0))
    assert m is not None and abs(np.degrees(m.roll_rad) - 2.0) < 0.3
    est.reset()
    assert est.update(turned(a, 4.0)) is None


def test_a_frame_of_another_size_is_a_bad_frame() -> None:
    with pytest.raises(BadFrame, match="camera is 200x200"):
        FrameMotionEstimator(K).update(np.zeros((100, 100, 3), dtype=np.uint8))
    with pytest.raises(BadFrame, match="uint8"):
        FrameMotionEstimator(K).update(np.zeros((200, 200, 3), dtype=np.float32))


def test_the_public_types_are_importable_from_frame_motion_too() -> None:
    from breathvl.perception import frame_motion, frame_motion_types

    for name in ("FrameMotion", "FrameMotionSettings", "MODELS", "swing_twist"):
        assert getattr(frame_motion, name) is getattr(frame_motion_types, name)


def test_swing_twist_splits_a_rotation_as_documented() -> None:
    roll, pitch, yaw = 0.3, 0.1, -0.2
    swing = Rotation.from_rotvec([pitch, yaw, 0.0]).as_matrix()
    r = swing @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()
    got_roll, (got_pitch, got_yaw), heading = swing_twist(r)
    assert got_roll == pytest.approx(roll, abs=1e-9)
    d = r[:, 2]  # where the new optical axis points
    assert (got_pitch, got_yaw) == pytest.approx((np.arctan2(-d[1], d[2]),
                                                  np.arctan2(d[0], d[2])), abs=1e-12)
    assert heading == pytest.approx(np.hypot(pitch, yaw), abs=1e-9)
    # pure turns: about +x tilts the axis to -y (pitch > 0), about +y to +x (yaw > 0)
    assert swing_twist(Rotation.from_rotvec([0.2, 0, 0]).as_matrix())[1][0] == \
        pytest.approx(0.2)
    assert swing_twist(Rotation.from_rotvec([0, 0.2, 0]).as_matrix())[1][1] == \
        pytest.approx(0.2)


def test_an_unknown_model_is_refused() -> None:
    with pytest.raises(ValueError, match="radial, rotation, similarity, essential"):
        FrameMotionSettings(model="optical-mouse")


# -- rendered frames ---------------------------------------------------------------
RENDER_K = Intrinsics(fx=81.3, fy=81.3, cx=64.0, cy=64.0, width=128, height=128)


@pytest.fixture(scope="module")
def renderer(_small_mesh):  # type: ignore[no-untyped-def]
    from breathvl.errors import RenderingUnavailable

    try:
        from breathvl.sim.render import BronchoscopeRenderer

        r = BronchoscopeRenderer(_small_mesh, RENDER_K, znear=0.05)
    except RenderingUnavailable as e:
        pytest.skip(f"no offscreen OpenGL: {e}")
    yield r
    r.close()


def _trachea_pose(z: float, x: float = 0.0) -> Pose:
    # in the trachea (radius 5 mm), looking down -z towards the carina
    return Pose.look_at(np.array([x, 1.0, z]), np.array([0.05, -0.1, -1.0]),
                        np.array([0.0, 1.0, 0.0]))


@pytest.mark.parametrize("rotvec_deg", [(0.0, 0.0, 3.0), (0.0, 0.0, -3.0), (1.5, -2.0, 2.0)])
def test_a_rendered_pair_gives_the_true_relative_rotation(
        renderer, small_map: AirwayMap, rotvec_deg: tuple[float, float, float]) -> None:  # type: ignore[no-untyped-def]
    p0 = _trachea_pose(30.0)
    rel = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    # camera k: turned by rel in camera k-1's frame and 0.6 mm further along its axis
    p1 = Pose(p0.rotation @ rel, p0.position + 0.6 * p0.forward)
    f0, f1 = renderer.render(p0).rgb, renderer.render(p1).rgb
    m = estimate_frame_motion(f0, f1, RENDER_K)
    assert m is not None
    truth = p0.rotation.T @ p1.rotation
    assert np.degrees(rotation_angle(m.rotation, truth)) < 1.0
    assert abs(np.degrees(m.roll_rad - swing_twist(truth)[0])) < 0.5
