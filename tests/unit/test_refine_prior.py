"""The refinement's prior (breathvl.registration.refine_prior): its cost by hand, its
refusals, the compass search that minimizes cost + prior (refine_many) and its
crossing of the wire."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.geometry import Pose
from breathvl.registration.optimizer import refine_many
from breathvl.registration.refine_prior import RefinePrior, RotationPrior
from services.common import wire
from tests.unit.test_registration_hypotheses import _BowlCost


def _about_z(angle: float) -> np.ndarray:
    return np.asarray(Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix())


def test_the_prior_is_squared_angles_and_a_squared_distance() -> None:
    prior = RefinePrior((RotationPrior(np.eye(3), 2.0), RotationPrior(_about_z(0.5), 0.1)),
                        np.array([1.0, 2.0, 3.0]), 0.5)
    rot = np.stack([np.eye(3), _about_z(0.3), _about_z(-0.2)])
    pos = np.array([[1.0, 2.0, 3.0], [4.0, 6.0, 3.0], [1.0, 2.0, 3.0]])
    expected = [2.0 * 0.0 + 0.1 * 0.5 ** 2,
                2.0 * 0.3 ** 2 + 0.1 * 0.2 ** 2 + 0.5 * (3.0 ** 2 + 4.0 ** 2),
                2.0 * 0.2 ** 2 + 0.1 * 0.7 ** 2]
    np.testing.assert_allclose(prior.cost(rot, pos), expected, rtol=1e-9)
    assert RefinePrior().cost(rot, pos).tolist() == [0.0, 0.0, 0.0]


def test_of_leaves_out_what_weighs_nothing() -> None:
    prior = RefinePrior.of([(np.eye(3), 0.0), (_about_z(1.0), 0.3), (None, 0.2)], None, 0.5)
    assert len(prior.rotations) == 1 and prior.rotations[0].weight == 0.3
    assert prior.position is None and prior.position_weight == 0.0


@pytest.mark.parametrize("kwargs, message", [
    ({"rotations": (RotationPrior(np.eye(2), 1.0),)}, "finite 3x3"),
    ({"rotations": (RotationPrior(np.eye(3), -1.0),)}, "weight must be >= 0"),
    ({"position_weight": 1.0}, "needs a position"),
    ({"position": np.zeros(2), "position_weight": 1.0}, "3 finite values"),
    ({"position": np.zeros(3), "position_weight": float("nan")}, "position weight"),
])
def test_a_malformed_prior_is_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RefinePrior(**kwargs)


def test_the_search_minimizes_cost_plus_prior_and_reports_the_cost_alone() -> None:
    # a bowl at x = 6 and a position prior at x = 0 of the same stiffness: the
    # optimum of the sum is half-way
    start = Pose(np.eye(3), np.zeros(3))
    prior = RefinePrior(position=np.zeros(3), position_weight=1.0)
    [free] = refine_many(_BowlCost(np.array([6.0, 0.0, 0.0])), None, [start],  # type: ignore[arg-type]
                         max_evaluations=300)
    [held] = refine_many(_BowlCost(np.array([6.0, 0.0, 0.0])), None, [start],  # type: ignore[arg-type]
                         max_evaluations=300, prior=prior)
    np.testing.assert_allclose(free.pose.position, [6.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(held.pose.position, [3.0, 0.0, 0.0], atol=0.05)
    assert held.cost == pytest.approx((6.0 - held.pose.position[0]) ** 2, rel=1e-9)
    # no prior and an empty one search alike
    [empty] = refine_many(_BowlCost(np.array([6.0, 0.0, 0.0])), None, [start],  # type: ignore[arg-type]
                          max_evaluations=300, prior=RefinePrior())
    np.testing.assert_array_equal(empty.pose.matrix, free.pose.matrix)


def test_the_prior_crosses_the_wire_bit_for_bit() -> None:
    prior = RefinePrior((RotationPrior(_about_z(0.123456789), 0.02),),
                        np.array([1.0 / 3.0, -2.5, 7.0]), 2e-4)
    back = wire.refine_prior_from_proto(wire.refine_prior_to_proto(prior))
    assert np.array_equal(back.rotations[0].rotation, prior.rotations[0].rotation)
    assert back.rotations[0].weight == 0.02
    assert back.position is not None and np.array_equal(back.position, prior.position)
    assert back.position_weight == 2e-4
    none = wire.refine_prior_from_proto(wire.refine_prior_to_proto(RefinePrior()))
    assert none.rotations == () and none.position is None
    msg = wire.refine_prior_to_proto(prior)
    del msg.rotations[0].rotation[8]
    with pytest.raises(ValueError, match="9 values"):
        wire.refine_prior_from_proto(msg)
