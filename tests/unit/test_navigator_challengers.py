"""The navigator's challengers (``NavigatorSettings.challengers``): a candidate that
explains the frame better than the reported pose, away from it, is refined and kept
as a hypothesis, costed every frame (its cost feeds the belief), and reported only
when the cost with the belief's prior says so; on the Y airway of tests/conftest.py
with the fake registrar of test_tracking_navigator.py."""

from __future__ import annotations

import numpy as np

from breathvl.airway.map import AirwayMap
from breathvl.evaluation.bench import ABLATIONS, NAVIGATOR_ABLATIONS, bench_options
from breathvl.geometry import Pose
from breathvl.perception.base import Z_DEPTH_RESPONSE
from breathvl.tracking.navigator import Hypothesis, Navigator, NavigatorSettings
from tests.unit.test_tracking_navigator import DEPTH, A, K, T, _DistanceRegistrar

LOW_COST = 0.002
"""Per mm from the target: A costs about 0.08 more than T, a gap the belief's prior
(about 0.2 against a place it has all but ruled out) outweighs on any one frame."""


class _Registrar(_DistanceRegistrar):
    """The distance registrar at LOW_COST per mm, its refinement leaving poses where
    they are (so that only the ranking moves the reported pose)."""

    mm_cost = LOW_COST

    def __init__(self, target: Pose) -> None:
        super().__init__(target, to_target=False)


def _navigator(small_map: AirwayMap, challengers: int) -> Navigator:
    """Started (known) at A, with T (20 mm down the RMB) as a second hypothesis, as a
    re-injected place would leave it."""
    settings = NavigatorSettings(roll_belief=False, spread_mass=0.0, challengers=challengers)
    nav = Navigator(small_map, K, A, settings, known_start=True)
    nav.hypotheses.append(Hypothesis(T, np.zeros(3), 0.0, np.inf))
    return nav


def _near(pose: Pose, where: Pose) -> bool:
    return float(np.linalg.norm(pose.position - where.position)) < 1.0


def test_a_challenger_that_explains_the_frame_better_is_kept_but_not_reported(
        small_map: AirwayMap) -> None:
    nav = _navigator(small_map, challengers=1)
    reg = _Registrar(T)
    step = nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None)
    assert _near(step.pose, A)  # the belief's prior outweighs the cost on one frame
    assert len(nav.hypotheses) == 2 and _near(nav.hypotheses[1].pose, T)
    assert nav.hypotheses[1].cost < nav.hypotheses[0].cost
    # every candidate costed and the lead refined, then the challenger refined apart
    assert len(reg.calls) == 2
    assert len(reg.calls[1][0]) == 1 and _near(reg.calls[1][0][0], T)
    # every pose costed counts: both calls' poses and one step of each refinement
    assert step.evaluations == len(reg.calls[0][0]) + len(reg.calls[1][0]) + 2
    # and on the next frame it is a candidate again
    nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None)
    assert any(_near(p, T) for p in reg.calls[2][0])


def test_the_belief_follows_a_challenger_until_it_is_reported(small_map: AirwayMap) -> None:
    nav = _navigator(small_map, challengers=1)
    reg = _Registrar(T)
    reached = next((i for i in range(80)
                    if _near(nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None).pose, T)), None)
    assert reached is not None and reached > 0, "the challenger never became the pose"
    for _ in range(10):
        assert _near(nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None).pose, T)
    assert nav.belief.mass_near(T.position, 6.0) > nav.belief.mass_near(A.position, 6.0)


def test_without_challengers_a_place_costed_once_is_forgotten(small_map: AirwayMap) -> None:
    nav = _navigator(small_map, challengers=0)
    reg = _Registrar(T)
    for _ in range(80):
        step = nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None)
        assert _near(step.pose, A)
        assert len(nav.hypotheses) == 1
    assert len(reg.calls) == 80  # one call per frame, as before


def test_a_challenger_that_explains_the_frame_worse_is_dropped(small_map: AirwayMap) -> None:
    nav = _navigator(small_map, challengers=1)
    reg = _Registrar(A)  # the frame is A's
    step = nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None)
    assert _near(step.pose, A)
    assert len(nav.hypotheses) == 1
    assert len(reg.calls) == 1  # nothing to refine beside the lead


def test_the_shipped_navigator_keeps_two_and_the_bench_row_none() -> None:
    assert bench_options().settings.navigator.challengers == 2
    opts = ABLATIONS["no-challengers"](bench_options())
    assert opts.settings.navigator.challengers == 0
    assert "no-challengers" in NAVIGATOR_ABLATIONS
