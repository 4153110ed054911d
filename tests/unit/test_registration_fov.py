"""The scope's field of view in registration and perception: the depth term compares
the grid cells inside it only, landmarks outside it are dropped."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.perception.base import Z_DEPTH_RESPONSE, LandmarkDetection
from breathvl.perception.stage import FovPerception, Percept
from breathvl.registration.cost import depth_term
from breathvl.registration.fam import FamCost


def test_depth_term_ignores_cells_outside_the_valid_mask() -> None:
    rng = np.random.default_rng(0)
    rendered = rng.uniform(5, 50, (3, 8, 8))
    estimated = rendered[1] * 0.3  # pose 1 is the truth, up to scale
    valid = np.zeros((8, 8), bool)
    valid[2:6, 1:7] = True
    spoiled = estimated.copy()
    spoiled[~valid] = rng.uniform(1, 100, int((~valid).sum()))
    whole = depth_term(spoiled, rendered)
    masked = depth_term(spoiled, rendered, valid)
    assert masked[1] == pytest.approx(0.0, abs=1e-9)
    assert whole[1] > 0.05
    # the same as the term on the valid cells alone
    sub = depth_term(spoiled[valid].reshape(4, 6), rendered[:, valid].reshape(3, 4, 6))
    assert masked == pytest.approx(sub)


def test_fam_cost_takes_the_field_of_view_at_the_camera_size(small_map: AirwayMap) -> None:
    k = Intrinsics(fx=64, fy=64, cx=50, cy=50, width=100, height=100)
    yy, xx = np.mgrid[0:100, 0:100]
    fov = np.hypot(xx + 0.5 - 50, yy + 0.5 - 50) <= 45
    cost = FamCost(small_map, k, render_width=16, response=Z_DEPTH_RESPONSE, fov=fov)
    assert cost.valid is not None and cost.valid.shape == cost.renderer.shape
    assert not cost.valid[0, 0] and cost.valid[8, 8]
    with pytest.raises(ValueError, match="field of view is 50x100"):
        FamCost(small_map, k, render_width=16, fov=fov[:, :50])
    with pytest.raises(ValueError, match="fewer than 4 cells"):
        FamCost(small_map, k, render_width=16, fov=np.zeros((100, 100), bool))


class _Fixed:
    def __init__(self, landmarks: tuple[LandmarkDetection, ...]) -> None:
        self.landmarks = landmarks

    def perceive(self, frame: np.ndarray) -> Percept:
        return Percept(depth=np.ones((4, 4), np.float32), response=Z_DEPTH_RESPONSE,
                       lumens=(), landmarks=self.landmarks)


def test_landmarks_outside_the_field_of_view_are_dropped() -> None:
    fov = np.zeros((10, 10), bool)
    fov[2:8, 2:8] = True
    dets = (LandmarkDetection("RMB", 5.0, 5.0, 0.9), LandmarkDetection("LMB", 0.5, 9.5, 0.9),
            LandmarkDetection("RUL", 12.0, 3.0, 0.9))
    p = FovPerception(_Fixed(dets), fov).perceive(np.zeros((10, 10, 3), np.uint8))
    assert [d.name for d in p.landmarks] == ["RMB"]


def test_nan_cells_of_the_grid_are_left_out_as_the_field_of_view_leaves_them(
        small_map: AirwayMap) -> None:
    """What a remote registrar sends (the grid, NaN outside the field of view) costs
    exactly what the full depth map costs with the field of view."""
    from breathvl.geometry import Pose
    from breathvl.registration.fam import depth_grid, fov_cells

    k = Intrinsics(fx=64, fy=64, cx=50, cy=50, width=100, height=100)
    yy, xx = np.mgrid[0:100, 0:100]
    fov = np.hypot(xx + 0.5 - 50, yy + 0.5 - 50) <= 45
    with_fov = FamCost(small_map, k, render_width=16, response=Z_DEPTH_RESPONSE, fov=fov)
    without = FamCost(small_map, k, render_width=16, response=Z_DEPTH_RESPONSE)
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 9.0, (100, 100)).astype(np.float32)
    grid = depth_grid(depth, without.renderer.shape)
    grid[~fov_cells(fov, without.renderer.shape)] = np.nan
    poses = [Pose.look_at(np.array([0.0, 0.5 * i, 30.0 - 4 * i]), np.array([0.0, 0.0, -1.0]),
                          np.array([0.0, 1.0, 0.0])) for i in range(4)]
    rot = np.stack([p.rotation for p in poses])
    pos = np.stack([p.position for p in poses])
    expected = with_fov.evaluate(rot, pos, with_fov.observe(depth)).depth
    got = without.evaluate(rot, pos, without.observe(grid)).depth
    assert got.tobytes() == expected.tobytes()
    assert not np.allclose(expected, without.evaluate(rot, pos, without.observe(depth)).depth)
    nothing = np.full(without.renderer.shape, np.nan, np.float32)
    nothing[0, :3] = 1.0
    with pytest.raises(ValueError, match="fewer than 4 finite cells"):
        without.observe(nothing)


def test_a_stage_answering_in_reduced_pixels_is_tested_at_frame_pixels() -> None:
    fov = np.zeros((20, 20), bool)
    fov[4:16, 4:16] = True
    dets = (LandmarkDetection("RMB", 5.0, 5.0, 0.9), LandmarkDetection("LMB", 1.5, 1.5, 0.9))
    p = FovPerception(_Fixed(dets), fov, scale=2).perceive(np.zeros((10, 10, 3), np.uint8))
    assert [(d.name, d.x, d.y) for d in p.landmarks] == [("RMB", 5.0, 5.0)]  # kept as given
