"""The navigator's dead reckoning (``NavigatorSettings.dead_reckon_cost``, off by
default, the bench's ``navigator/dead-reckoning``): a frame that no candidate
explains, even refined, reports the frame motion's prediction instead of the refined
candidate; on the Y airway of tests/conftest.py with the fake registrar of
test_tracking_navigator.py."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.evaluation.bench import ABLATIONS, bench_options
from breathvl.geometry import Pose, rotation_angle
from breathvl.perception.base import Z_DEPTH_RESPONSE, DepthResponse, LandmarkDetection
from breathvl.registration.refine_prior import RefinePrior
from breathvl.registration.stage import Registered, ScoredHypotheses
from breathvl.tracking.navigator import Navigator, NavigatorSettings, NavigatorStep
from tests.unit.test_navigator_motion_roll import _Motion
from tests.unit.test_tracking_navigator import DEPTH, MM_COST, A, K, _DistanceRegistrar, _look

TURN = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]).as_matrix()


MOTION = _Motion(Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix(), 0.5,
                 np.array([0.0, 0.0, 3.0]))  # rolled 0.3 rad, 3 mm along the view


class _TurningRefinement(_DistanceRegistrar):
    """Cost = MM_COST per mm from the target; the refinement moves a pose 1 mm toward
    the target (onto it when closer) and turns it a quarter turn: a search that, far
    from any pose explaining the frame, turns the view where nothing holds it."""

    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        scored = super().register_hypotheses(depth, response, landmarks, poses, prior_cost,
                                             refine, max_evaluations, refine_prior)
        refined = []
        for i in scored.refined_index:
            p = poses[i]
            gap = self.target.position - p.position
            d = float(np.linalg.norm(gap))
            moved = self.target.position if d <= 1.0 else p.position + gap / d
            cost = MM_COST * float(np.linalg.norm(moved - self.target.position))
            refined.append(Registered(Pose(p.rotation @ TURN, moved), cost,
                                      float(scored.costs[i]), 5, ()))
        return ScoredHypotheses(scored.costs, scored.refined_index, tuple(refined))


RECKON = 0.1  # the bench row's threshold


def _settings(**changes: float) -> NavigatorSettings:
    # no belief (its cost), no roll belief (its candidates), no rotation prior: the
    # candidates are the hypothesis and its prediction, ranked by their cost alone
    return replace(NavigatorSettings(use_belief=False, roll_belief=False, rotation_weight=0.0,
                                     motion_rotation_weight=0.0, dead_reckon_cost=RECKON),
                   **changes)


def _step(small_map: AirwayMap, target: Pose, motion: _Motion | None,
          **changes: float) -> NavigatorStep:
    nav = Navigator(small_map, K, A, _settings(**changes), known_start=True)
    return nav.step(_TurningRefinement(target, to_target=False), DEPTH, Z_DEPTH_RESPONSE, (),
                    None, motion=motion)


def _prediction() -> Pose:
    return Navigator.predicted(A, np.zeros(3), MOTION)


def test_a_frame_no_candidate_explains_reports_the_frame_motion_s_prediction(
        small_map: AirwayMap) -> None:
    far = _look((0.0, 0.0, 2.0))  # 15 mm beyond the prediction: every cost > 0.1
    step = _step(small_map, far, MOTION)
    predicted = _prediction()
    np.testing.assert_allclose(step.pose.position, predicted.position, atol=1e-12)
    np.testing.assert_allclose(step.pose.rotation, predicted.rotation, atol=1e-12)
    # the prediction: 3 mm down the trachea (A looks along -z) and rolled 0.3 rad
    np.testing.assert_allclose(step.pose.position, [0.0, 0.0, 17.0], atol=1e-12)
    assert step.cost > RECKON


def test_without_dead_reckoning_the_refined_candidate_is_reported(
        small_map: AirwayMap) -> None:  # the shipped settings: off
    far = _look((0.0, 0.0, 2.0))
    step = _step(small_map, far, MOTION, dead_reckon_cost=math.inf)
    # the refinement's quarter turn, 1 mm on from the prediction toward the target
    np.testing.assert_allclose(step.pose.position, [0.0, 0.0, 16.0], atol=1e-9)
    assert rotation_angle(step.pose.rotation, _prediction().rotation) > 1.5


def test_a_frame_the_refinement_explains_reports_the_refinement(
        small_map: AirwayMap) -> None:
    near = _look((0.0, 0.0, 16.5))  # 0.5 mm from the prediction: refined onto it
    step = _step(small_map, near, MOTION)
    np.testing.assert_allclose(step.pose.position, near.position, atol=1e-12)
    assert step.cost == 0.0
    assert rotation_angle(step.pose.rotation, _prediction().rotation) > 1.5


def test_without_a_frame_motion_there_is_nothing_to_reckon_with(
        small_map: AirwayMap) -> None:
    far = _look((0.0, 0.0, 2.0))
    step = _step(small_map, far, None)
    # the hypothesis where it was, refined: 1 mm toward the target, turned
    np.testing.assert_allclose(step.pose.position, [0.0, 0.0, 19.0], atol=1e-9)
    np.testing.assert_allclose(step.pose.rotation, A.rotation @ TURN, atol=1e-12)


def test_it_is_off_by_default_and_the_bench_row_switches_it_on() -> None:
    assert math.isinf(bench_options().settings.navigator.dead_reckon_cost)
    opts = ABLATIONS["dead-reckoning"](bench_options())
    assert opts.settings.navigator.dead_reckon_cost == RECKON


