"""The depth grid a remote registrar is sent (breathvl.registration.stage.depth_grid):
the same registration as the full depth map."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import Z_DEPTH_RESPONSE
from breathvl.registration.cost import CostWeights
from breathvl.registration.depth_render import DepthRenderer
from breathvl.registration.options import RegistrationOptions
from breathvl.registration.stage import (
    LocalRegistrar,
    check_depth_shape,
    depth_grid,
    grid_shape,
)

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)


def _pose(z: float, x: float = 0.0) -> Pose:
    return Pose.look_at(np.array([x, 0.0, z]), np.array([0.0, 0.0, -1.0]),
                        np.array([0.0, 1.0, 0.0]))


@pytest.mark.parametrize("k,width", [(K, 16), (K, 24),
                                     (Intrinsics(fx=800.0, fy=460.0, cx=640.0, cy=360.0,
                                                 width=1280, height=720), 24),
                                     (Intrinsics(fx=90.0, fy=90.0, cx=50.0, cy=30.0,
                                                 width=100, height=61), 16)])
def test_grid_shape_is_the_renderers(small_map: AirwayMap, k: Intrinsics, width: int) -> None:
    assert grid_shape(k, width) == DepthRenderer(small_map, k, width=width).shape


def test_a_registrar_given_the_grid_registers_as_one_given_the_full_map(
        small_map: AirwayMap) -> None:
    full = 0.1 * DepthRenderer(small_map, K, width=64).render_poses([_pose(15.0, 0.5)])[0]
    options = RegistrationOptions(optimizer="batched", render_width=16)
    registrar = LocalRegistrar(small_map, K, CostWeights(), options)
    grid = depth_grid(full, grid_shape(K, 16))
    assert grid.shape == (16, 16) and grid.dtype == np.float32
    cost = registrar.cost(Z_DEPTH_RESPONSE)
    assert cost.observe(grid).depth.tobytes() == cost.observe(full).depth.tobytes()
    a = registrar.register(full, Z_DEPTH_RESPONSE, (), _pose(19.0, -1.0), reorient=True)
    b = registrar.register(grid, Z_DEPTH_RESPONSE, (), _pose(19.0, -1.0), reorient=True)
    assert a.pose.matrix.tobytes() == b.pose.matrix.tobytes()
    assert (a.cost, a.evaluations) == (b.cost, b.evaluations)
    starts = [_pose(19.0, -1.0), _pose(30.0)]
    h1 = registrar.register_hypotheses(full, Z_DEPTH_RESPONSE, (), starts, None, 1, 20)
    h2 = registrar.register_hypotheses(grid, Z_DEPTH_RESPONSE, (), starts, None, 1, 20)
    assert h1.costs.tobytes() == h2.costs.tobytes()
    assert h1.refined[0].pose.matrix.tobytes() == h2.refined[0].pose.matrix.tobytes()


def test_depth_at_the_frame_working_or_grid_size_only_is_taken() -> None:
    check_depth_shape(np.ones((64, 64)), K, 16)
    check_depth_shape(np.ones((16, 16)), K, 16)
    hd = Intrinsics(fx=800.0, fy=460.0, cx=640.0, cy=360.0, width=1280, height=720)
    check_depth_shape(np.ones((180, 320)), hd, 24)   # the working size (1/4)
    check_depth_shape(np.ones((14, 24)), hd, 24)     # the grid
    for shape in [(32, 64), (10, 10), (16, 16, 1)]:
        with pytest.raises(ValueError, match="expected the camera's 64x64"):
            check_depth_shape(np.ones(shape), K, 24)
