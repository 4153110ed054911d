"""Perception at a working resolution (breathvl.perception.working)."""

from __future__ import annotations

import numpy as np

from breathvl.geometry import Intrinsics
from breathvl.perception.base import LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.perception.working import (
    landmarks_to_frame,
    lumens_to_frame,
    reduce_frame,
    working_factor,
    working_intrinsics,
)


def test_working_factor_leaves_bench_frames_alone_and_halves_large_ones() -> None:
    assert working_factor(200, 200) == 1
    assert working_factor(282, 282) == 1          # 79 524 px: still at most 80 000
    assert working_factor(400, 400) == 2          # 200 x 200
    assert working_factor(800, 800) == 4
    assert working_factor(1280, 720) == 4         # 320 x 180 = 57 600 px
    assert working_factor(1920, 1080) == 8        # 240 x 135; /4 would be 129 600 px


def test_reduce_frame_is_the_mean_of_each_block() -> None:
    frame = np.zeros((4, 8, 3), np.uint8)
    frame[:2, :2] = [[[0, 10, 20], [4, 10, 20]], [[8, 10, 20], [12, 10, 20]]]  # mean 6
    frame[2:, 4:] = 200
    out = reduce_frame(frame, 2)
    assert out.shape == (2, 4, 3)
    assert out[0, 0].tolist() == [6, 10, 20]
    assert out[1, 2].tolist() == [200, 200, 200] and out[0, 1].tolist() == [0, 0, 0]
    assert reduce_frame(frame, 1) is frame
    assert reduce_frame(np.full((9, 17, 3), 7, np.uint8), 4).shape == (2, 4, 3)


def test_working_intrinsics_scale_pixels_and_keep_distortion() -> None:
    k = Intrinsics(fx=800.0, fy=460.0, cx=640.0, cy=360.0, width=1280, height=720,
                   distortion=(0.1, -0.02, 0.0, 0.0, 0.0))
    w = working_intrinsics(k, 4)
    assert (w.fx, w.fy, w.cx, w.cy, w.width, w.height) == (200.0, 115.0, 160.0, 90.0, 320, 180)
    assert tuple(w.distortion) == tuple(k.distortion)
    assert working_intrinsics(k, 1) is k


def test_coordinates_found_at_the_working_size_come_back_in_frame_pixels() -> None:
    lumen = Lumen(track_id=0, x=10.5, y=20.0, area=12.0, level=0, parent_id=None,
                  darkness=0.5, age=0)
    (m,) = lumens_to_frame((lumen,), 4)
    assert (m.x, m.y, m.area, m.darkness) == (42.0, 80.0, 192.0, 0.5)
    (d,) = landmarks_to_frame((LandmarkDetection("RMB", 3.0, 5.5, 0.9),), 2)
    assert (d.name, d.x, d.y, d.visibility) == ("RMB", 6.0, 11.0, 0.9)
