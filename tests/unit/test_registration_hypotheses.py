"""Costing many pose hypotheses at once (LocalRegistrar.register_hypotheses) and the
lockstep compass search (refine_many), on the Y airway and on a hand-made cost."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import Z_DEPTH_RESPONSE
from breathvl.registration.cost import CostWeights
from breathvl.registration.depth_render import DepthRenderer
from breathvl.registration.fam import FamCost, FrameObservation
from breathvl.registration.optimizer import BatchedPatternSearch, SearchSpace, refine_many
from breathvl.registration.options import RegistrationOptions
from breathvl.registration.stage import LocalRegistrar

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
WEIGHTS = CostWeights(depth=0.5, landmarks=0.0, centerline=0.05, barrier=2.0)  # navigator's
OPTIONS = RegistrationOptions(optimizer="batched", render_width=16)


def _pose(z: float, x: float = 0.0, tilt: float = 0.0) -> Pose:
    # in the trachea, looking down -z towards the carina
    return Pose.look_at(np.array([x, 0.0, z]), np.array([tilt, 0.0, -1.0]),
                        np.array([0.0, 1.0, 0.0]))


TRUTH = _pose(15.0, x=0.5)
STARTS = [_pose(19.0, x=-1.0), _pose(15.0, x=1.5, tilt=0.15), _pose(30.0), _pose(8.0, x=2.0)]


@pytest.fixture
def registrar(small_map: AirwayMap) -> LocalRegistrar:
    return LocalRegistrar(small_map, K, WEIGHTS, OPTIONS)


@pytest.fixture
def observed(small_map: AirwayMap) -> np.ndarray:
    """The true depth at TRUTH, full frame size, at another scale (relative depth)."""
    return 0.1 * DepthRenderer(small_map, K, width=64).render_poses([TRUTH])[0]


def _fam(registrar: LocalRegistrar, depth: np.ndarray) -> tuple[FamCost, FrameObservation]:
    cost = registrar.cost(Z_DEPTH_RESPONSE)
    return cost, cost.observe(depth)


def _evaluate(cost: FamCost, obs: FrameObservation, poses: list[Pose]) -> np.ndarray:
    return np.asarray(cost.evaluate(np.stack([p.rotation for p in poses]),
                                    np.stack([p.position for p in poses]), obs).total)


def test_costs_are_the_fam_cost_at_the_given_poses(registrar: LocalRegistrar,
                                                   observed: np.ndarray) -> None:
    scored = registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), STARTS, None,
                                           refine=0, max_evaluations=20)
    cost, obs = _fam(registrar, observed)
    np.testing.assert_allclose(scored.costs, _evaluate(cost, obs, STARTS), rtol=1e-12)
    assert scored.refined_index == () and scored.refined == ()
    # each pose costs what it costs alone (no batch effect)
    for pose, c in zip(STARTS, scored.costs, strict=True):
        assert _evaluate(cost, obs, [pose])[0] == pytest.approx(c, rel=1e-12)


def test_the_lowest_cost_plus_prior_are_refined_and_a_prior_changes_which(
        registrar: LocalRegistrar, observed: np.ndarray) -> None:
    plain = registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), STARTS, None,
                                          refine=2, max_evaluations=20)
    by_cost = tuple(int(i) for i in np.argsort(plain.costs)[:2])
    assert plain.refined_index == by_cost
    # a prior on the cheapest pose larger than any cost gap sends it to the back
    prior = np.zeros(len(STARTS))
    prior[by_cost[0]] = 10.0
    biased = registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), STARTS, prior,
                                           refine=2, max_evaluations=20)
    np.testing.assert_array_equal(biased.costs, plain.costs)
    assert by_cost[0] not in biased.refined_index
    assert biased.refined_index == tuple(int(i) for i in np.argsort(plain.costs + prior)[:2])
    # more refinements asked for than poses: all of them
    every = registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), STARTS[:2], None,
                                          refine=5, max_evaluations=20)
    assert sorted(every.refined_index) == [0, 1]


def test_refinement_never_raises_the_cost_and_keeps_the_budget(
        registrar: LocalRegistrar, observed: np.ndarray) -> None:
    budget = 25
    scored = registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), STARTS, None,
                                           refine=len(STARTS), max_evaluations=budget)
    assert len(scored.refined) == len(STARTS)
    for i, r in zip(scored.refined_index, scored.refined, strict=True):
        assert r.initial_cost == pytest.approx(scored.costs[i], rel=1e-12)
        assert r.cost <= scored.costs[i]
        assert 1 <= r.evaluations <= budget
    # the start nearest the truth gets closer to it
    near = scored.refined[scored.refined_index.index(1)]
    assert np.linalg.norm(near.pose.position - TRUTH.position) < \
        np.linalg.norm(STARTS[1].position - TRUTH.position)


def test_bad_inputs_are_refused(registrar: LocalRegistrar, observed: np.ndarray) -> None:
    with pytest.raises(ValueError, match="depth map is 32x64"):
        registrar.register_hypotheses(observed[:, :32], Z_DEPTH_RESPONSE, (), STARTS, None,
                                      refine=1, max_evaluations=10)
    with pytest.raises(ValueError, match="at least one pose"):
        registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), [], None,
                                      refine=1, max_evaluations=10)
    with pytest.raises(ValueError, match=r"prior_cost has shape \(3,\), expected \(4,\)"):
        registrar.register_hypotheses(observed, Z_DEPTH_RESPONSE, (), STARTS, np.zeros(3),
                                      refine=1, max_evaluations=10)


def test_refine_many_from_one_start_is_the_batched_pattern_search(
        registrar: LocalRegistrar, observed: np.ndarray) -> None:
    cost, obs = _fam(registrar, observed)
    for start in STARTS[:2]:
        [many] = refine_many(cost, obs, [start], max_evaluations=30)
        one = BatchedPatternSearch(max_evaluations=30).optimize(cost, obs, start)
        np.testing.assert_allclose(many.pose.position, one.pose.position, atol=1e-9)
        np.testing.assert_allclose(many.pose.rotation, one.pose.rotation, atol=1e-9)
        assert many.cost == pytest.approx(one.cost, rel=1e-12)
        assert many.initial_cost == pytest.approx(one.initial_cost, rel=1e-12)
        # BatchedPatternSearch counts one more: its result re-evaluates the optimum
        assert one.evaluations == many.evaluations + 1


def test_refine_many_in_lockstep_equals_each_start_alone(
        registrar: LocalRegistrar, observed: np.ndarray) -> None:
    cost, obs = _fam(registrar, observed)
    together = refine_many(cost, obs, STARTS, max_evaluations=30)
    assert refine_many(cost, obs, [], max_evaluations=30) == []
    for start, r in zip(STARTS, together, strict=True):
        [alone] = refine_many(cost, obs, [start], max_evaluations=30)
        np.testing.assert_allclose(r.pose.position, alone.pose.position, atol=1e-9)
        np.testing.assert_allclose(r.pose.rotation, alone.pose.rotation, atol=1e-9)
        assert r.evaluations == alone.evaluations


# -- refine_many on a hand-made cost ---------------------------------------------------
@dataclass
class _Total:
    total: np.ndarray


class _BowlCost:
    """|position - centre|² (mm²): the compass search walks straight to the centre.
    Counts its calls and refuses more than ``max_calls`` (a search that never ends)."""

    def __init__(self, centre: np.ndarray, max_calls: int = 500) -> None:
        self.centre = centre
        self.calls = 0
        self.poses = 0
        self.max_calls = max_calls

    def evaluate(self, rotations: np.ndarray, positions: np.ndarray,
                 observation: object) -> _Total:
        self.calls += 1
        if self.calls > self.max_calls:
            raise RuntimeError(f"evaluate called more than {self.max_calls} times")
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        self.poses += len(pos)
        return _Total(((pos - self.centre) ** 2).sum(axis=1))


def test_refine_many_walks_a_bowl_to_its_centre() -> None:
    centre = np.array([1.5, -3.0, 4.5])  # whole multiples of the 1.5 mm step
    bowl = _BowlCost(centre)
    start = Pose(np.eye(3), np.zeros(3))
    [r] = refine_many(bowl, None, [start], max_evaluations=200)  # type: ignore[arg-type]
    np.testing.assert_allclose(r.pose.position, centre, atol=1e-9)
    assert r.cost == pytest.approx(0.0, abs=1e-12)
    assert r.initial_cost == pytest.approx(1.5 ** 2 + 3.0 ** 2 + 4.5 ** 2)
    assert r.evaluations <= 200
    assert bowl.poses == r.evaluations  # every costed pose is counted once


def test_refine_many_stops_at_the_box() -> None:
    far = np.array([0.0, 0.0, 100.0])  # beyond the 12 mm translation bound
    [r] = refine_many(_BowlCost(far), None, [Pose(np.eye(3), np.zeros(3))],  # type: ignore[arg-type]
                      max_evaluations=400, space=SearchSpace())
    np.testing.assert_allclose(r.pose.position, [0.0, 0.0, 12.0], atol=1e-9)


@pytest.mark.parametrize("budget", [2, 5, 13, 14])
def test_refine_many_keeps_small_budgets(budget: int) -> None:
    bowl = _BowlCost(np.array([9.0, 9.0, 9.0]))
    [r] = refine_many(bowl, None, [Pose(np.eye(3), np.zeros(3))],  # type: ignore[arg-type]
                      max_evaluations=budget)
    assert r.evaluations <= budget
    assert bowl.poses == r.evaluations


def test_refine_many_with_a_budget_of_one_returns_the_start() -> None:
    bowl = _BowlCost(np.array([3.0, 0.0, 0.0]), max_calls=50)
    start = Pose(np.eye(3), np.zeros(3))
    [r] = refine_many(bowl, None, [start], max_evaluations=1)  # type: ignore[arg-type]
    np.testing.assert_array_equal(r.pose.position, start.position)
    assert r.evaluations == 1
