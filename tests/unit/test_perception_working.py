"""Perception at a working resolution (breathvl.perception.working)."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics
from breathvl.perception.base import Z_DEPTH_RESPONSE, LandmarkDetection
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.lumens import Lumen
from breathvl.perception.stage import Percept
from breathvl.perception.working import (
    WorkingPerception,
    landmarks_to_frame,
    lumens_to_frame,
    reduce_frame,
    working_factor,
    working_intrinsics,
)
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.semantic.working import WorkingBackend
from breathvl.tracking.methods import get_method
from breathvl.tracking.tracker import local_tracker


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


class _Recording:
    """Perceives a frame as one lumen at its centre and a depth map of its size."""

    def __init__(self) -> None:
        self.shapes: list[tuple[int, ...]] = []

    def perceive(self, frame: np.ndarray) -> Percept:
        self.shapes.append(frame.shape)
        h, w = frame.shape[:2]
        lumen = Lumen(track_id=0, x=w / 2, y=h / 2, area=4.0, level=0, parent_id=None,
                      darkness=0.5, age=0)
        return Percept(depth=np.ones((h, w), np.float32), response=Z_DEPTH_RESPONSE,
                       lumens=(lumen,), landmarks=(LandmarkDetection("RMB", 1.0, 2.0, 0.9),))


def test_working_perception_perceives_the_reduced_frame_and_answers_in_frame_pixels() -> None:
    inner = _Recording()
    hd = Intrinsics(fx=800.0, fy=800.0, cx=640.0, cy=360.0, width=1280, height=720)
    stage = WorkingPerception(inner, hd)
    p = stage.perceive(np.zeros((720, 1280, 3), np.uint8))
    assert inner.shapes == [(180, 320, 3)]
    assert p.depth.shape == (180, 320)  # registration resamples it to its grid
    assert (p.lumens[0].x, p.lumens[0].y, p.lumens[0].area) == (640.0, 360.0, 64.0)
    assert (p.landmarks[0].x, p.landmarks[0].y) == (4.0, 8.0)
    # a frame already at the working size (a gateway's reduced JPEG decoding) as it is
    again = stage.perceive(np.zeros((180, 320, 3), np.uint8))
    assert inner.shapes[-1] == (180, 320, 3) and again.lumens[0].x == 640.0
    small = Intrinsics(fx=100.0, fy=100.0, cx=100.0, cy=100.0, width=200, height=200)
    same = WorkingPerception(inner, small).perceive(np.zeros((200, 200, 3), np.uint8))
    assert inner.shapes[-1] == (200, 200, 3) and same.lumens[0].x == 100.0


class _Backend:
    name = "fake"

    def __init__(self) -> None:
        self.shapes: list[tuple[int, ...]] = []

    def propose(self, frame: np.ndarray, frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        self.shapes.append(frame.shape)
        return SemanticProposal(branch="RMB", insertion_depth=0.5,
                                landmarks=(ProposedLandmark("RMB", 10.0, 20.0),),
                                description="", confidence=0.9, frame=frame_index,
                                latency_ms=1.0, backend=self.name)


def test_working_backend_proposes_from_the_reduced_frame_with_landmarks_in_frame_pixels() -> None:
    inner = _Backend()
    p = WorkingBackend(inner, 2).propose(np.zeros((400, 400, 3), np.uint8), 7, None)
    assert inner.shapes == [(200, 200, 3)]
    assert (p.landmarks[0].x, p.landmarks[0].y, p.frame, p.branch) == (20.0, 40.0, 7, "RMB")
    with pytest.raises(ValueError, match="working factor"):
        WorkingBackend(inner, 0)


def test_a_tracker_given_the_frame_at_its_working_size_tracks_as_given_the_full_frame(
        small_map: AirwayMap) -> None:
    """What the gateway does with a large JPEG (decoded reduced) gives the library's
    poses, and any other size is refused, changing nothing."""
    k = Intrinsics(fx=300.0, fy=300.0, cx=256.0, cy=144.0, width=512, height=288)
    assert working_factor(k.width, k.height) == 2
    estimator = ShadingDepthEstimator(working_intrinsics(k, 2))
    y, x = np.mgrid[0:288, 0:512]
    r = np.hypot(x - 256, y - 144)
    frames = [np.repeat(np.clip(230 - 200 * np.exp(-(r / (40 + 5 * i)) ** 2), 0, 255)
                        .astype(np.uint8)[:, :, None], 3, axis=2) for i in range(3)]
    full = local_tracker(small_map, k, get_method("fam"), estimator, working_resolution=True)
    small = local_tracker(small_map, k, get_method("fam"), estimator, working_resolution=True)
    for i, f in enumerate(frames):
        a = full.process(f, i, i / 15)
        b = small.process(reduce_frame(f, 2), i, i / 15)
        assert np.array_equal(a.pose.matrix, b.pose.matrix) and a.branch == b.branch
    before = small.checkpoint()
    with pytest.raises(BadFrame, match="300x200 px but the camera is 512x288"):
        small.process(np.zeros((200, 300, 3), np.uint8), 3, 0.2)
    assert small.checkpoint() == before
