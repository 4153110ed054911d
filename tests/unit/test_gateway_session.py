"""The gateway's Track session without services: the start an OpenSession asks for
reaches the tracker (or is refused naming the field), and a frame's tracking quality
reaches its PoseUpdate. The downstream channels point nowhere and are never called."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Pose
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.start import StartHint
from breathvl.tracking.status import OK
from breathvl.tracking.tracker import FrameUpdate, initial_pose
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common import wire
from services.gateway.pipeline import pose_update
from services.gateway.session import Downstream, InvalidSession, open_session
from services.gateway.settings import GatewaySettings
from tests.protos import camera_proto


class _Store:
    """The map store of one patient with one map version."""

    def __init__(self, amap: AirwayMap) -> None:
        self.amap = amap

    def resolve(self, patient_id: str, version: int) -> int:
        return 1

    def get(self, patient_id: str, version: int = 0) -> tuple[AirwayMap, int]:
        return self.amap, 1


class _Downstream(Downstream):
    def prepare(self, *args: Any, **kwargs: Any) -> None:  # no service to warm up
        pass


@pytest.fixture
def downstream(small_map: AirwayMap) -> Iterator[Downstream]:
    d = _Downstream(GatewaySettings(), _Store(small_map))  # type: ignore[arg-type]
    yield d
    d.close()


def _open(start: tracking_pb2.TrackStart | None, method: str = "fam"
          ) -> tracking_pb2.OpenSession:
    return tracking_pb2.OpenSession(patient_id="P1", camera=camera_proto(), fps=15.0,
                                    method=method, start=start)


def test_a_branch_start_reaches_the_tracker(downstream: Downstream,
                                            small_map: AirwayMap) -> None:
    msg = _open(wire.start_to_proto(StartHint(branch="RMB", insertion_depth=0.5)))
    session = open_session(msg, downstream)
    try:
        assert session.tracker.start == StartHint(branch="RMB", insertion_depth=0.5)
        # the Y airway's RMB runs from the carina (0, 0, 0) to (15, 0, -20): half way
        np.testing.assert_allclose(session.tracker.state.pose.position, [7.5, 0.0, -10.0],
                                   atol=1e-9)
        np.testing.assert_allclose(session.tracker.state.pose.forward, [0.6, 0.0, -0.8],
                                   atol=1e-9)
    finally:
        session.close()


def test_a_pose_start_is_the_first_pose_and_no_start_is_the_methods_own(
        downstream: Downstream, small_map: AirwayMap) -> None:
    pose = Pose(np.eye(3), np.array([1.0, 2.0, 30.0]))
    session = open_session(_open(wire.start_to_proto(StartHint(pose=pose))), downstream)
    try:
        np.testing.assert_allclose(session.tracker.state.pose.position, [1.0, 2.0, 30.0])
    finally:
        session.close()
    session = open_session(_open(None), downstream)
    try:
        assert session.tracker.start is None
        np.testing.assert_allclose(session.tracker.state.pose.position,
                                   initial_pose(small_map.tree).position)
    finally:
        session.close()


@pytest.mark.parametrize("start, words", [
    (tracking_pb2.TrackStart(branch=tracking_pb2.BranchStart(branch="RUL", insertion_depth=0.5)),
     "start.branch: start branch 'RUL' is not in the map"),
    (tracking_pb2.TrackStart(branch=tracking_pb2.BranchStart(branch="RMB", insertion_depth=1.2)),
     r"insertion_depth must be in \[0, 1\], got 1.2"),
    (tracking_pb2.TrackStart(branch=tracking_pb2.BranchStart(branch="RMB", insertion_depth=-0.1)),
     r"insertion_depth must be in \[0, 1\]"),
    (tracking_pb2.TrackStart(), "start: set branch"),
    (tracking_pb2.TrackStart(pose=common_pb2.Pose()), "start.pose"),
])
def test_a_bad_start_is_refused_naming_the_field(downstream: Downstream,
                                                 start: tracking_pb2.TrackStart,
                                                 words: str) -> None:
    with pytest.raises(InvalidSession, match=words):
        open_session(_open(start), downstream)


def _update(quality: TrackingQuality | None) -> FrameUpdate:
    return FrameUpdate(frame=7, timestamp=0.5, pose=Pose(np.eye(3), np.array([1.0, 2.0, 3.0])),
                       branch="RMB", insertion_depth=0.25, semantic_valid=False, cost=None,
                       timing_ms={"frame": 3.0}, status=OK, quality=quality)


def test_pose_update_carries_the_frames_tracking_quality() -> None:
    msg = pose_update(_update(TrackingQuality(TrackingState.LOST, 0.125, 42.5)), 4.0)
    assert (msg.tracking_state, msg.confidence, msg.position_spread_mm) == ("lost", 0.125, 42.5)
    assert msg.HasField("confidence") and msg.HasField("position_spread_mm")
    assert wire.quality_from_proto(msg) == TrackingQuality(TrackingState.LOST, 0.125, 42.5)
    assert math.isnan(msg.cost) and msg.latency_ms["gateway"] == 4.0


def test_pose_update_of_a_method_without_quality_leaves_the_fields_absent() -> None:
    msg = pose_update(_update(None), 4.0)
    assert msg.tracking_state == ""
    assert not msg.HasField("confidence") and not msg.HasField("position_spread_mm")
    assert wire.quality_from_proto(msg) is None


def test_a_sessions_optics_crop_its_frames_and_mask_its_depth_grid(
        downstream: Downstream) -> None:
    from breathvl.errors import BadFrame
    from breathvl.io.optics import FieldOfView, ScopeOptics
    from services.gateway.pipeline import decode_ahead
    from services.gateway.stages import RemoteRegistrar

    optics = ScopeOptics(crop=(10, 6, 200, 200), fov=FieldOfView("circle",
                                                                 circle=(100.0, 100.0, 90.0)))
    msg = _open(None)
    msg.optics.CopyFrom(wire.optics_to_proto(optics, 200, 200))
    session = open_session(msg, downstream)
    try:
        assert session.optics == optics
        registrar = session.tracker.registrar
        assert isinstance(registrar, RemoteRegistrar) and registrar.outside is not None
        outside = registrar.outside  # the grid cells sent as NaN
        assert outside.shape == (24, 24) and outside[0, 0] and not outside[12, 12]
        session.last_index = 99  # frame 0 is not perceived ahead (no service here)
        recorded = np.random.default_rng(1).integers(0, 256, (220, 230, 3), dtype=np.uint8)
        got = decode_ahead(session, tracking_pb2.Frame(
            image=wire.encode_image(recorded, "png"), index=0))
        assert not isinstance(got, BadFrame)
        np.testing.assert_array_equal(got[0], recorded[6:206, 10:210])
        short = decode_ahead(session, tracking_pb2.Frame(
            image=wire.encode_image(recorded[:205], "png"), index=1))
        assert isinstance(short, BadFrame) and "does not contain the optics' crop" in str(short)
    finally:
        session.close()
    msg.optics.fov.circle.r = 2.0
    with pytest.raises(InvalidSession, match="optics.fov: the field of view leaves fewer "
                                             "than 4 cells of the 24x24 depth grid"):
        open_session(msg, downstream)
    msg.method = "semantic-only"
    msg.optics.fov.circle.cx = 10.0
    with pytest.raises(InvalidSession, match="principal point lies outside"):
        open_session(msg, downstream)
