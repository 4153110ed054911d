"""The depth grid a remote registrar is sent (breathvl.registration.fam.depth_grid):
the same registration as the full depth map."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import Z_DEPTH_RESPONSE
from breathvl.registration.cost import CostWeights
from breathvl.registration.depth_render import DepthRenderer
from breathvl.registration.fam import depth_grid
from breathvl.registration.options import RegistrationOptions
from breathvl.registration.stage import (
    LocalRegistrar,
    check_depth_shape,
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


def test_area_sampling_averages_each_cell_and_center_sampling_reads_its_centre() -> None:
    # 4x4 -> 2x2: each cell holds 2x2 pixels; its centre lies between them
    depth = np.array([[1, 3, 10, 10],
                      [5, 7, 10, 30],
                      [2, 2, 4, 4],
                      [2, 2, 4, 100]], dtype=np.float32)
    area = depth_grid(depth, (2, 2), "area")
    center = depth_grid(depth, (2, 2), "center")
    assert area.tolist() == [[4.0, 15.0], [2.0, 28.0]]
    assert center.tolist() == [[4.0, 15.0], [2.0, 28.0]]  # bilinear at a 2x2 centre = mean
    # 6x6 -> 2x2: cells of 3x3 pixels, centred on a pixel: the centre reads that pixel
    depth = np.arange(36, dtype=np.float32).reshape(6, 6)
    depth[1, 1] = 1000.0
    assert depth_grid(depth, (2, 2), "center")[0, 0] == 1000.0
    assert depth_grid(depth, (2, 2), "area")[0, 0] == pytest.approx(
        (0 + 1 + 2 + 6 + 1000 + 8 + 12 + 13 + 14) / 9, rel=1e-6)
    # a grid is returned as it is, whatever the sampling
    grid = np.ones((2, 2), dtype=np.float32)
    assert depth_grid(grid, (2, 2), "center") is grid
    with pytest.raises(ValueError, match="unknown depth sampling 'mean'"):
        depth_grid(depth, (2, 2), "mean")


@pytest.mark.parametrize("sampling", ["area", "center"])
def test_a_registrar_given_its_own_sampling_of_the_grid_registers_as_from_the_full_map(
        small_map: AirwayMap, sampling: str) -> None:
    full = 0.1 * DepthRenderer(small_map, K, width=64).render_poses([_pose(15.0, 0.5)])[0]
    options = RegistrationOptions(optimizer="batched", render_width=16, depth_sampling=sampling)
    registrar = LocalRegistrar(small_map, K, CostWeights(), options)
    grid = depth_grid(full, grid_shape(K, 16), sampling)
    cost = registrar.cost(Z_DEPTH_RESPONSE)
    assert cost.depth_sampling == sampling
    assert cost.observe(full).depth.tobytes() == grid.tobytes()
    starts = [_pose(19.0, -1.0), _pose(30.0)]
    h1 = registrar.register_hypotheses(full, Z_DEPTH_RESPONSE, (), starts, None, 1, 20)
    h2 = registrar.register_hypotheses(grid, Z_DEPTH_RESPONSE, (), starts, None, 1, 20)
    assert h1.costs.tobytes() == h2.costs.tobytes()
    assert h1.refined[0].pose.matrix.tobytes() == h2.refined[0].pose.matrix.tobytes()


def test_the_two_samplings_differ_where_a_cell_straddles_a_lumen_edge(
        small_map: AirwayMap) -> None:
    full = DepthRenderer(small_map, K, width=64).render_poses([_pose(15.0, 0.5)])[0]
    area = depth_grid(full, grid_shape(K, 16), "area")
    center = depth_grid(full, grid_shape(K, 16), "center")
    assert not np.array_equal(area, center)
    # at the rays the 16-px renderer casts, the centre sampling is nearer to its render
    rendered = DepthRenderer(small_map, K, width=16).render_poses([_pose(15.0, 0.5)])[0]
    assert np.abs(center - rendered).mean() < np.abs(area - rendered).mean()
