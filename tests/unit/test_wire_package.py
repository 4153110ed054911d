"""The wire package on its own (``breathvl_wire``, protos/python): its conversions
give what the library's give, bit for bit where files are written from them.

The ``frames.jsonl`` record has one builder (:mod:`breathvl_wire.records`) that the
library, the gateway's recordings and the client use; the library validates and
writes it with pydantic, the client with :func:`~breathvl_wire.records.record_line`:
the two must write the same bytes. Reference values come from the library (scipy,
pydantic), not from the code under test.
"""

from __future__ import annotations

import math
import random
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import TRACKING_STATES, FrameEstimate
from breathvl.io.tum import tum_line as library_tum_line
from breathvl.perception.base import LandmarkDetection
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.run import frame_estimate
from breathvl.tracking.status import OK, SEMANTIC_ONLY, FrameStatus, is_held
from breathvl.tracking.tracker import FrameUpdate
from breathvl_wire import records
from breathvl_wire.camera import camera_from_proto
from breathvl_wire.poses import pose_from_proto, quaternion_to_matrix
from breathvl_wire.tracking import pose_update_record, proposal_to_dict, quality_from_proto
from breathvl_wire.v1 import tracking_pb2
from services.common import wire

WEIRD_FLOATS = [0.0, -0.0, 1.0, 0.1, 1 / 3, 1e-5, 1.25e-5, -9.99e-5, 1e-4, 1.5e-7, 5e-324,
                123456789.0, 1e15, 9999999999999998.0, 1e16, 1.2345678901234567e16, 1e21,
                -1e300, 1.7976931348623157e308, math.nan, math.inf, -math.inf]
WEIRD_TEXT = ["", "RMB", "Trachea/LMB", 'say "hi"', "back\\slash", "tab\there", "new\nline",
              "\x00\x01\x1f\x7f", "é ü 中文 🫁", "\u2028\u2029"]


def _random_float(rng: random.Random) -> float:
    kind = rng.randrange(4)
    if kind == 0:
        return rng.choice(WEIRD_FLOATS)
    if kind == 1:
        return rng.uniform(-1000.0, 1000.0)
    if kind == 2:
        return 10 ** rng.uniform(-9, 20) * rng.choice((1, -1))
    return round(rng.uniform(0.0, 100.0), 3)


def _random_record(rng: random.Random) -> dict[str, Any]:
    def point() -> Any:
        return type("P", (), {"name": rng.choice(WEIRD_TEXT), "x": _random_float(rng),
                              "y": _random_float(rng)})()

    proposal = None
    if rng.random() < 0.6:
        proposal = {"branch": rng.choice([None, *WEIRD_TEXT]),
                    "insertion_depth": _random_float(rng),
                    "landmarks": records.landmark_dicts(point() for _ in range(rng.randrange(3))),
                    "description": rng.choice(WEIRD_TEXT), "confidence": _random_float(rng),
                    "frame": rng.randrange(10**6), "latency_ms": _random_float(rng),
                    "backend": "atlas", "rejected": rng.choice([None, "no answer"]),
                    "branch_posterior": rng.choice([None, {t: _random_float(rng)
                                                           for t in WEIRD_TEXT[:4]}]),
                    "branch_insertion_depth": None}
    quality = rng.choice([None, {"tracking_state": rng.choice(TRACKING_STATES),
                                 "confidence": rng.random(),
                                 "position_spread_mm": abs(_random_float(rng))}])
    if quality is not None and not math.isfinite(quality["position_spread_mm"]):
        quality["position_spread_mm"] = 1e6
    status = rng.choice([None, "ok", "semantic-only", "held:frame-dropped", "held:no-structure"])
    return records.frame_record(
        t=_random_float(rng) if rng.random() < 0.3 else rng.randrange(1000) / 15.0,
        frame=rng.randrange(10**9), branch=rng.choice([None, *WEIRD_TEXT]),
        insertion_depth=rng.choice([None, _random_float(rng)]),
        landmarks=[point() for _ in range(rng.randrange(4))],
        semantic_valid=rng.random() < 0.5, status=status,
        cost=rng.choice([None, _random_float(rng)]),
        timing_ms={k: _random_float(rng) for k in rng.sample(["frame", "perception",
                                                              "registration", "gateway"], 2)},
        proposal=proposal, quality=quality)


def test_record_line_writes_the_bytes_pydantic_writes() -> None:
    rng = random.Random(29)
    for _ in range(3000):
        rec = _random_record(rng)
        if rec["proposal"] is None and rec["status"] == "semantic-only":
            rec["landmarks"] = []
        assert records.record_line(rec) == FrameEstimate.model_validate(rec).model_dump_json()


@pytest.mark.parametrize("value", WEIRD_FLOATS)
def test_each_float_is_written_as_pydantic_writes_it(value: float) -> None:
    rec = records.frame_record(value, 0, None, None, (), False, None, None,
                               {"frame": value}, None)
    assert records.record_line(rec) == FrameEstimate.model_validate(rec).model_dump_json()


def _proposal() -> SemanticProposal:
    return SemanticProposal(branch="RMB", insertion_depth=0.25,
                            landmarks=(ProposedLandmark("RUL", 10.5, 3.25),), description="x",
                            confidence=0.8, frame=4, latency_ms=12.5, backend="atlas",
                            branch_posterior={"RMB": 0.8, "LMB": 0.2},
                            branch_insertion_depth={"RMB": 0.25, "LMB": 0.5})


@pytest.mark.parametrize("status,with_proposal,quality", [
    (OK, True, TrackingQuality(TrackingState.UNCERTAIN, 0.4, 12.0)),
    (OK, False, None),
    (SEMANTIC_ONLY, True, TrackingQuality(TrackingState.TRACKING, 1.0, 0.0)),
    (SEMANTIC_ONLY, False, None),
    (FrameStatus.held_because("no-structure"), False, None),
])
def test_the_library_and_the_stack_write_the_same_record(
        status: FrameStatus, with_proposal: bool, quality: TrackingQuality | None) -> None:
    """breathvl track's record of a FrameUpdate, and the gateway's / client's record
    of the PoseUpdate the gateway sends for it (with the proposal it sent before).
    (One key per map: a proto map does not keep the order of its keys.)"""
    proposal = None
    if with_proposal:
        proposal = SemanticProposal(
            branch="RMB", insertion_depth=0.25, landmarks=(ProposedLandmark("RUL", 10.5, 3.25),),
            description="x", confidence=0.8, frame=4, latency_ms=12.5, backend="atlas",
            branch_posterior={"RMB": 0.8}, branch_insertion_depth={"RMB": 0.25})
    lms = () if status == SEMANTIC_ONLY else (LandmarkDetection("RUL", 1.5, 2.25, 0.9),)
    rot = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    u = FrameUpdate(frame=4, timestamp=4 / 15, pose=Pose(rot, np.array([1.0, 2.0, 3.0])),
                    branch="RMB", insertion_depth=0.3125, semantic_valid=with_proposal,
                    cost=None if status.held else 0.123456789, status=status,
                    timing_ms={"perception": 1.23456}, landmarks=lms,
                    proposal=proposal, quality=quality)
    msg = tracking_pb2.PoseUpdate(  # as services/gateway/track.py sends it
        frame=u.frame, timestamp=u.timestamp, pose=wire.pose_to_proto(u.pose),
        branch=u.branch or "", insertion_depth=u.insertion_depth or 0.0,
        semantic_valid=u.semantic_valid, cost=math.nan if u.cost is None else u.cost,
        latency_ms=u.timing_ms, status=str(u.status),
        landmarks=[wire.landmark_to_proto(d) for d in u.landmarks],
        **wire.quality_fields(u.quality))
    sent = None if proposal is None else proposal_to_dict(wire.proposal_to_proto(proposal))
    stack = pose_update_record(msg, sent)
    library = frame_estimate(u)
    assert records.record_line(stack) == library.model_dump_json()


@pytest.mark.parametrize("proposal", [
    _proposal(),
    SemanticProposal.rejection("no answer", frame=3, latency_ms=2.0, backend="openai"),
    SemanticProposal(branch="LMB", insertion_depth=1.5, landmarks=(), description="",
                     confidence=-0.5, frame=0, latency_ms=0.0, backend="atlas"),
    SemanticProposal(branch="LMB", insertion_depth=0.5, landmarks=(), description="",
                     confidence=0.5, frame=0, latency_ms=0.0, backend="atlas",
                     branch_posterior={"LMB": 1.0}, branch_insertion_depth={}),
])
def test_a_proposal_on_the_wire_reads_as_the_librarys_dict(proposal: SemanticProposal) -> None:
    msg = wire.proposal_to_proto(proposal)
    assert proposal_to_dict(msg) == wire.proposal_from_proto(msg).to_dict()
    msg.confidence, msg.insertion_depth = math.nan, 7.0
    msg.branch_posterior["RMB"] = -1.0
    assert proposal_to_dict(msg) == wire.proposal_from_proto(msg).to_dict()


def test_the_quality_is_clamped_as_the_librarys() -> None:
    msg = tracking_pb2.PoseUpdate(tracking_state="lost", confidence=1.5, position_spread_mm=-2.0)
    q = wire.quality_from_proto(msg)
    assert q is not None and quality_from_proto(msg) == q.to_dict()
    assert quality_from_proto(tracking_pb2.PoseUpdate()) is None


def test_a_pose_off_the_wire_gives_the_librarys_tum_line() -> None:
    """The client writes poses.tum from the quaternion the gateway computed from the
    matrix it sends: the same line as the library's from that matrix."""
    rng = np.random.default_rng(29)
    for i in range(500):
        rot = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        if i % 2:  # an optimizer's rotation, a little off orthogonal
            rot = rot + rng.normal(scale=1e-9, size=(3, 3))
        pose = Pose(rot, rng.normal(scale=100.0, size=3))
        got = pose_from_proto(wire.pose_to_proto(pose))
        assert got.exact and np.array_equal(got.rotation, pose.rotation)
        assert np.array_equal(got.canonical_quaternion, pose.quaternion_wxyz)
        assert records.tum_line(0.2, got.position, got.canonical_quaternion) == \
            library_tum_line(0.2, pose)
    for [pa, pb] in zip(wire.poses_to_proto([pose]), [wire.pose_to_proto(pose)], strict=True):
        assert pa == pb


def test_a_quaternion_only_pose_has_scipys_matrix() -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        q = rng.normal(size=4)
        want = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        assert np.array_equal(quaternion_to_matrix(q), want)
    msg = wire.pose_to_proto(Pose(want, np.zeros(3)))
    del msg.rotation[:]
    got = pose_from_proto(msg)
    assert not got.exact
    np.testing.assert_array_equal(got.rotation, wire.pose_from_proto(msg).rotation)


def test_the_camera_off_the_wire_is_the_librarys() -> None:
    k = Intrinsics(fx=120.0, fy=121.0, cx=99.5, cy=100.5, width=200, height=180,
                   distortion=(-0.2, 0.05, 0.001, 0.0, 0.0))
    c = camera_from_proto(wire.intrinsics_to_proto(k))
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.distortion) == \
        (k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.distortion)


def test_held_statuses_are_the_librarys() -> None:
    for code in ("FRAME_DROPPED", "BAD_FRAME", "BAD_POSE"):
        assert records.held_status(code) == str(FrameStatus.frame_error(code))
    for text in (None, "ok", "held", "held:x", "semantic-only", "ok:x", "unknown"):
        assert records.is_held(text) == is_held(text), text
    assert records.TRACKING_STATES == TRACKING_STATES


def test_the_records_module_imports_only_the_standard_library() -> None:
    code = ("import sys, breathvl_wire.records; "
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "('numpy', 'google', 'grpc', 'breathvl')]; print(bad); assert not bad")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
