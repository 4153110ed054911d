"""The roll belief (breathvl.tracking.roll_belief): evidence, forgetting, switching."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.geometry import Pose, rotation_angle
from breathvl.tracking.roll_belief import RollBelief, RollSettings


def test_it_starts_unresolved_and_flat_costs_leave_it_so() -> None:
    r = RollBelief()
    assert not r.resolved
    for _ in range(50):
        r.observe(np.full(8, 0.03))  # a round tube: every roll costs the same
    np.testing.assert_allclose(r.probability, 1 / 8)
    assert not r.resolved and r.switch() is None


def test_one_frame_cannot_resolve_it_several_that_agree_do() -> None:
    s = RollSettings()
    r = RollBelief(s)
    costs = np.full(8, 0.1)
    costs[0] = 0.0  # the reported roll fits, every other roll is far worse
    r.observe(costs)
    # one frame multiplies every other bin by at most floor + (1 - floor) e^-5
    ratio = s.floor + (1 - s.floor) * np.exp(-0.1 / s.temperature)
    expected0 = 1.0 / (1.0 + 7 * ratio)
    assert r.probability[0] == pytest.approx(expected0, rel=1e-9)
    assert not r.resolved
    frames = 1
    while not r.resolved:
        r.observe(costs)
        frames += 1
    # bin 0 after each frame (forgetting 3 % per frame, r = 0.503): 0.22, 0.36, 0.52,
    # 0.67, 0.79: the fifth frame passes resolved_above (0.7)
    assert frames == 5


def test_it_switches_only_when_another_roll_has_settled() -> None:
    r = RollBelief()
    r.probability = np.eye(8)[0] * 0.9 + 0.1 / 8
    costs = np.full(8, 0.1)
    costs[4] = 0.0  # 180 degrees from the reported roll fits
    turns = []
    for _ in range(20):
        r.observe(costs)
        angle = r.switch()
        if angle is not None:
            turns.append(angle)
            costs = np.roll(costs, -4)  # the pose turned: the good roll is now bin 0
    assert turns == [pytest.approx(np.pi)]
    assert r.resolved and int(np.argmax(r.probability)) == 0


def test_rolled_poses_turn_about_the_optical_axis() -> None:
    r = RollBelief(RollSettings(bins=4))
    pose = Pose.look_at(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, -1.0]),
                        np.array([0.0, 1.0, 0.0]))
    rolled = r.rolled(pose)
    assert len(rolled) == 3
    for k, p in enumerate(rolled, start=1):
        np.testing.assert_allclose(p.position, pose.position)
        np.testing.assert_allclose(p.forward, pose.forward, atol=1e-12)
        assert rotation_angle(pose.rotation, p.rotation) == pytest.approx(
            min(k, 4 - k) * np.pi / 2)


def test_state_round_trips_and_bad_state_is_refused() -> None:
    r = RollBelief()
    r.observe(np.linspace(0.0, 0.07, 8))
    back = RollBelief()
    back.restore(r.state())
    np.testing.assert_allclose(back.probability, r.probability, rtol=1e-12)
    with pytest.raises(ValueError, match="8 bins"):
        back.restore([0.5, 0.5])
    with pytest.raises(ValueError, match="at least 2 bins"):
        RollBelief(RollSettings(bins=1))
