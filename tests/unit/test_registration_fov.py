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
