"""The navigator's frame motion (part 6) and roll belief (part 7), on the Y airway of
tests/conftest.py with the fake registrars of test_tracking_navigator.py."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Pose, rotation_angle
from breathvl.perception.base import Z_DEPTH_RESPONSE, DepthResponse, LandmarkDetection
from breathvl.registration.refine_prior import RefinePrior
from breathvl.registration.stage import ScoredHypotheses
from breathvl.tracking.navigator import Navigator, NavigatorSettings
from breathvl.tracking.quality import TrackingState
from tests.unit.test_tracking_navigator import DEPTH, A, K, _DistanceRegistrar, _look

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class _Motion:
    rotation: FloatArray
    quality: float
    translation_mm: FloatArray | None


def _roll(angle: float) -> FloatArray:
    return Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()


def test_the_frame_motion_predicts_a_candidate_and_anchors_the_rotation_prior(
        small_map: AirwayMap) -> None:
    # no belief (its cost would add to the prior), no roll belief, no rotation prior
    # from the last pose: the motion's rotation prior alone
    s = NavigatorSettings(use_belief=False, roll_belief=False, rotation_weight=0.0)
    nav = Navigator(small_map, K, A, s, known_start=True)
    reg = _DistanceRegistrar(_look((0.0, 0.0, 17.0)), to_target=False)
    motion = _Motion(_roll(0.3), 0.5, np.array([0.0, 0.0, 3.0]))
    nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None, motion=motion)
    poses, prior, _ = reg.calls[0]
    # the hypothesis where it was, then moved by the motion: 3 mm along its view
    # (down the trachea: -z) and rolled 0.3 rad
    assert len(poses) == 2
    np.testing.assert_allclose(poses[1].position, [0.0, 0.0, 17.0], atol=1e-12)
    assert rotation_angle(poses[1].rotation, A.rotation @ _roll(0.3)) < 1e-6
    # the rotation prior is measured from the prediction: q · 0.05 · 0.3² for the
    # pose that did not turn, 0 for the prediction
    assert prior[1] == pytest.approx(0.0, abs=1e-12)
    assert prior[0] == pytest.approx(0.5 * s.motion_rotation_weight * 0.3 ** 2, rel=1e-9)


def test_the_belief_moves_by_the_measured_advance(small_map: AirwayMap) -> None:
    s = NavigatorSettings(roll_belief=False, belief_from_registration=False)
    moved = Navigator(small_map, K, A, s, known_start=True)
    held = Navigator(small_map, K, A, s, known_start=True)
    forward = _Motion(np.eye(3), 1.0, np.array([0.0, 0.0, 4.0]))
    for _ in range(3):
        moved.hold(forward)
        held.hold(None)
    # 3 x 4 mm down the trachea from A (z = 20): the belief's mass is near z = 8
    at = np.array([0.0, 0.0, 8.0])
    assert moved.belief.mass_near(at, 3.0) > 0.5
    assert moved.belief.mass_near(at, 3.0) > 3 * held.belief.mass_near(at, 3.0)
    # a motion below the quality floor is no motion: the belief diffuses
    weak = Navigator(small_map, K, A, s, known_start=True)
    for _ in range(3):
        weak.hold(_Motion(np.eye(3), s.motion_min_quality / 2, np.array([0.0, 0.0, 4.0])))
    np.testing.assert_allclose(weak.belief.probability, held.belief.probability)


class _RollRegistrar(_DistanceRegistrar):
    """Cost = distance term + ROLL_COST · (1 - cos(roll from the target's)): the
    target's roll is the only one that fits."""

    ROLL_COST = 0.05

    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        scored = super().register_hypotheses(depth, response, landmarks, poses, prior_cost,
                                             refine, max_evaluations, refine_prior)
        extra = np.array([self.ROLL_COST * (1.0 - np.cos(rotation_angle(
            self.target.rotation, p.rotation))) for p in poses])
        costs = scored.costs + extra
        refined = tuple(r.__class__(r.pose, r.cost + float(extra[i]), r.initial_cost,
                                    r.evaluations, r.landmarks)
                        for i, r in zip(scored.refined_index, scored.refined, strict=True))
        self.calls[-1] = (self.calls[-1][0], self.calls[-1][1], costs)
        return ScoredHypotheses(costs, scored.refined_index, refined)


def test_a_flipped_roll_is_unresolved_then_turned_once_the_evidence_settles(
        small_map: AirwayMap) -> None:
    s = NavigatorSettings(belief_places=0)
    truth = A
    flipped = Pose(A.rotation @ _roll(np.pi), A.position)
    nav = Navigator(small_map, K, flipped, s, known_start=True)
    reg = _RollRegistrar(truth, to_target=False)
    states, turned_at = [], None
    for frame in range(15):
        step = nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None)
        poses, prior, _ = reg.calls[-1]
        # the roll evidence: the pose at the belief's 7 other rolls, never chosen as such
        assert len(poses) == 1 + 7 and np.all(np.isinf(prior[1:]))
        states.append(step.quality.state)
        if turned_at is None and rotation_angle(step.pose.rotation, truth.rotation) < 1e-6:
            turned_at = frame
    # the flipped pose never reads as tracking; several frames of evidence, not one,
    # turn it (the same frame reports the turned pose), and then it is resolved
    assert turned_at is not None and 2 <= turned_at <= 10
    assert all(st != TrackingState.TRACKING for st in states[:turned_at + 1])
    assert states[turned_at + 1] == TrackingState.TRACKING and nav.roll.resolved


def test_a_round_tube_never_resolves_the_roll(small_map: AirwayMap) -> None:
    nav = Navigator(small_map, K, A, NavigatorSettings(belief_places=0), known_start=True)
    reg = _DistanceRegistrar(A, to_target=False)  # no roll in the cost
    for _ in range(10):
        step = nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None)
        assert step.quality.state == TrackingState.UNCERTAIN
    assert not nav.roll.resolved
    # the checkpoint keeps it
    again = Navigator(small_map, K, A, NavigatorSettings(belief_places=0), known_start=True)
    again.restore(nav.state())
    np.testing.assert_allclose(again.roll.probability, nav.roll.probability)


def test_the_reported_spread_is_a_multiple_of_the_belief_radius_that_holds_90_percent(
        small_map: AirwayMap) -> None:
    nav = Navigator(small_map, K, A, known_start=True)
    q = nav.hold()
    radius = nav.belief.radius_holding(A.position, 0.9)
    assert q.position_spread_mm == pytest.approx(nav.settings.spread_scale * radius)
    assert 4.0 < radius < 15.0  # a 4 mm start, one frame of 2.5 mm motion
