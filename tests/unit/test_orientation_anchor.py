"""The orientation anchor (breathvl.tracking.orientation_anchor): set on tracking
frames, carried by the measured rotation on the others, fading with age."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.errors import InvalidCheckpoint
from breathvl.geometry import rotation_angle
from breathvl.tracking.orientation_anchor import AnchorSettings, OrientationAnchor


def _rot(axis: str, degrees: float) -> np.ndarray:
    return Rotation.from_euler(axis, degrees, degrees=True).as_matrix()


def test_switched_off_it_keeps_nothing() -> None:
    assert OrientationAnchor().on  # on by default
    a = OrientationAnchor(AnchorSettings(weight=0.0))
    assert not a.on
    a.advance(True, np.eye(3), None)
    a.advance(False, np.eye(3), _rot("z", 10))
    assert a.rotation is None and a.ahead(_rot("z", 10)) is None and a.state() is None


def test_a_tracking_frame_anchors_and_the_next_one_needs_no_anchor() -> None:
    a = OrientationAnchor(AnchorSettings(weight=0.05))
    assert a.ahead(None) is None  # no tracking frame yet
    reported = _rot("x", 30)
    a.advance(True, reported, _rot("z", 5))
    np.testing.assert_array_equal(a.rotation, reported)
    assert a.age == 0
    # the frame after a tracking one: the navigator's own rotation prior covers it
    assert a.ahead(_rot("z", 5)) is None


def test_untrusted_frames_carry_it_by_the_measured_rotation() -> None:
    a = OrientationAnchor(AnchorSettings(weight=0.05, fade_frames=10))
    start = _rot("x", 30)
    a.advance(True, start, None)
    # three untrusted frames, the scope rolling 20° per frame about its optical axis
    # (z); one without a measured rotation keeps the anchor where it was
    for turn in (_rot("z", 20), None, _rot("z", 20)):
        a.advance(False, np.eye(3), turn)  # the reported rotation is not used
    assert a.age == 3
    np.testing.assert_allclose(a.rotation, start @ _rot("z", 40), atol=1e-12)
    ahead = a.ahead(_rot("z", 20))
    assert ahead is not None
    assert np.degrees(rotation_angle(start, ahead)) == pytest.approx(60.0)
    # the weight halves after fade_frames: 0.05 / (1 + 3 / 10)
    assert a.weight() == pytest.approx(0.05 / 1.3)
    for _ in range(7):
        a.advance(False, np.eye(3), None)
    assert a.weight() == pytest.approx(0.025)
    # a tracking frame anchors again
    a.advance(True, np.eye(3), _rot("z", 20))
    np.testing.assert_array_equal(a.rotation, np.eye(3))
    assert a.age == 0 and a.weight() == pytest.approx(0.05)


def test_its_state_comes_back_exactly_and_a_bad_one_is_refused() -> None:
    a = OrientationAnchor(AnchorSettings(weight=0.05))
    a.advance(True, _rot("y", 12.5), None)
    a.advance(False, np.eye(3), _rot("z", 3))
    b = OrientationAnchor(AnchorSettings(weight=0.05))
    b.restore(a.state())
    np.testing.assert_array_equal(b.rotation, a.rotation)
    assert b.age == a.age == 1
    b.restore(None)
    assert b.rotation is None and b.age == 0
    with pytest.raises(InvalidCheckpoint, match="orientation anchor"):
        b.restore({"rotation": [[1, 0], [0, 1]], "age": 1})
    with pytest.raises(InvalidCheckpoint, match="orientation anchor"):
        b.restore({"rotation": np.eye(3).tolist(), "age": -1})


def test_a_frame_without_a_measured_rotation_ages_it_more_and_bad_settings_are_refused(
        ) -> None:
    a = OrientationAnchor(AnchorSettings(weight=0.04, fade_frames=10, unmeasured_age=5))
    a.advance(True, np.eye(3), None)
    a.advance(False, np.eye(3), None)
    a.advance(False, np.eye(3), _rot("z", 1))
    assert a.age == pytest.approx(6.0)
    assert a.weight() == pytest.approx(0.04 / 1.6)
    for bad in ({"weight": -1.0}, {"fade_frames": 0.0}, {"unmeasured_age": 0.0}):
        with pytest.raises(ValueError, match="orientation anchor"):
            AnchorSettings(**bad)
