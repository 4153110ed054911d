"""Sessions that survive their gateway: checkpoints in Redis, resume by session id.

redis-server, the perception, registration and vlm services and two gateways as
real processes on loopback; the phantom case (seed 11) streamed with the client's
own ``TrackStream`` (fast, replay schedule: deterministic), first uninterrupted,
then with the gateway killed mid-stream. The resumed session's poses must equal
the uninterrupted ones (tolerance 1e-6 mm and 1e-9 in the rotation matrix: the
checkpoint restores the tracker's state exactly and the frames after it are sent
again).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
import redis

from breathvl.airway.io import load_map
from breathvl.io.case import read_camera
from breathvl.io.video import read_frames
from breathvl_client.grpc_track import TrackConfig, TrackOutcome, TrackStream
from breathvl_wire.v1 import tracking_pb2, tracking_pb2_grpc
from services.common import wire
from services.common.maps import MapStore
from tests.stack.processes import ServiceProcess, free_port
from tests.stack.services import TOKEN, Stack, start_stack

pytestmark = pytest.mark.slow
FRAMES = 30
KILL_AT = 17  # the frame whose sending kills the gateway
PATIENT = "resume-11"
OTHER = "resume-gone"
DRAIN_TIMEOUT_S = 60.0
AUTH = [("authorization", f"Bearer {TOKEN}")]


@pytest.fixture(scope="module")
def stack(tracking_case: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = start_stack(tmp_path_factory.mktemp("resume-stack"),
                    names=("perception", "registration", "vlm"))
    try:
        # a drain ends when the session is checkpointed: the deployed 5 s bound on it
        # is short for a loaded machine (a frame in flight, a vlm answer awaited)
        gateway = s.service("gateway")
        gateway.env = dict(gateway.env, BREATHVL_DRAIN_TIMEOUT_S=str(DRAIN_TIMEOUT_S))
        gateway.start()
        amap = load_map(tracking_case / "airway.ply", tracking_case / "centerline.json")
        store = MapStore(redis.Redis.from_url(s.redis.url))
        store.put(PATIENT, amap, "mesh+centerline")
        store.put(OTHER, amap, "mesh+centerline")
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def frames(tracking_case: Path) -> list[np.ndarray]:
    return list(read_frames(tracking_case / "video.mp4"))[:FRAMES]


def config(case: Path, patient: str = PATIENT) -> TrackConfig:
    k, fps = read_camera(case / "camera.json")
    return TrackConfig(patient_id=patient, camera=k, fps=fps, schedule="replay",
                       image_format="png", fast=True, resume_timeout_s=90.0)


def stream(target: str, cfg: TrackConfig, frames: Iterator[np.ndarray] | list[np.ndarray]
           ) -> TrackOutcome:
    with grpc.insecure_channel(target) as ch:
        return TrackStream(ch, cfg, frames, AUTH).run()


def acting_at(frames: list[np.ndarray], at: int, action: Callable[[], None]
              ) -> Iterator[np.ndarray]:
    """The frames, calling ``action`` just before frame ``at`` is handed out."""
    for i, f in enumerate(frames):
        if i == at:
            action()
        yield f


def assert_same_poses(got: TrackOutcome, expected: TrackOutcome) -> None:
    _, a, ra = got.collector.records()
    _, b, rb = expected.collector.records()
    assert [r["frame"] for r in ra] == [r["frame"] for r in rb] == list(range(FRAMES))
    for pa, pb in zip(a, b, strict=True):
        assert np.linalg.norm(pa.position - pb.position) < 1e-6
        assert np.abs(pa.rotation - pb.rotation).max() < 1e-9


@pytest.fixture(scope="module")
def uninterrupted(stack: Stack, tracking_case: Path, frames: list[np.ndarray]) -> TrackOutcome:
    out = stream(stack.gateway, config(tracking_case), frames)
    assert out.error is None and out.reconnects == 0
    return out


def checkpoint_keys(stack: Stack) -> list[bytes]:
    return list(redis.Redis.from_url(stack.redis.url).scan_iter(match="breathvl:session:*"))


def test_a_normal_close_leaves_no_checkpoint(stack: Stack, uninterrupted: TrackOutcome) -> None:
    assert checkpoint_keys(stack) == []
    session = uninterrupted.collector.session
    assert session is not None and session["state"] == "closed"
    assert session["last_frame"] == FRAMES - 1


def test_the_session_resumes_after_the_gateway_is_killed(
        stack: Stack, tracking_case: Path, frames: list[np.ndarray],
        uninterrupted: TrackOutcome) -> None:
    gateway = stack.service("gateway")
    restarted = threading.Event()

    def kill_and_restart() -> None:
        gateway.kill()  # SIGKILL: no drain, the last periodic checkpoint is all there is

        def restart() -> None:
            gateway.start()
            restarted.set()
        threading.Thread(target=restart, daemon=True).start()

    out = stream(stack.gateway, config(tracking_case), acting_at(frames, KILL_AT,
                                                                  kill_and_restart))
    assert restarted.wait(120)
    assert out.error is None, out.error
    assert out.reconnects >= 1 and out.frames_lost == 0
    assert out.frames_sent == FRAMES
    assert_same_poses(out, uninterrupted)
    states = [s["state"] for s in out.collector.statuses]
    assert states[0] == "ready" and "resumed" in states and states[-1] == "closed"
    resumed = next(s for s in out.collector.statuses if s["state"] == "resumed")
    # periodic checkpoints (every 5 frames, at most 5 later while a vlm request runs):
    # the resumed session starts at the last one before the kill
    assert 4 <= resumed["last_frame"] < KILL_AT
    assert checkpoint_keys(stack) == []  # closed normally after the resume


def test_the_session_resumes_on_a_second_gateway(
        stack: Stack, tracking_case: Path, frames: list[np.ndarray],
        uninterrupted: TrackOutcome, tmp_path: Path) -> None:
    ports = {"grpc": free_port(), "rest": free_port()}
    env = dict(stack.env(), BREATHVL_GRPC_PORT=str(ports["grpc"]),
               BREATHVL_REST_PORT=str(ports["rest"]))
    second = ServiceProcess("gateway", env, tmp_path / "logs",
                            grpc_target=f"127.0.0.1:{ports['grpc']}",
                            http_url=f"http://127.0.0.1:{ports['rest']}/healthz").start()
    first = stack.service("gateway")
    try:
        # the client knows both gateways (pick_first: the first, then the second)
        target = f"ipv4:{stack.gateway},127.0.0.1:{ports['grpc']}"
        # SIGTERM: the gateway drains: it checkpoints the session and tells the client
        out = stream(target, config(tracking_case),
                     acting_at(frames, KILL_AT, lambda: first.stop(DRAIN_TIMEOUT_S + 30)))
        assert out.error is None, out.error
        assert out.reconnects >= 1 and out.frames_lost == 0
        assert_same_poses(out, uninterrupted)
        resumed = next(s for s in out.collector.statuses if s["state"] == "resumed")
        # the drain checkpointed the session at the last frame it tracked
        assert 4 <= resumed["last_frame"] < KILL_AT
        drained = [json.loads(line) for line in first.log.read_text().splitlines()
                   if "checkpointed for shutdown" in line]
        assert [d["session"] for d in drained] == [resumed["session_id"]]
        assert "session resumed" in second.log.read_text()
    finally:
        second.stop()
        first.start()


def _resume(stack: Stack, case: Path, session_id: str, patient: str = PATIENT,
            **fields: object) -> grpc.RpcError:
    k, fps = read_camera(case / "camera.json")
    msg = tracking_pb2.OpenSession(patient_id=patient, resume_session_id=session_id,
                                   **fields)  # type: ignore[arg-type]
    with grpc.insecure_channel(stack.gateway) as ch:
        stub = tracking_pb2_grpc.TrackerStub(ch)
        with pytest.raises(grpc.RpcError) as err:
            list(stub.Track(iter([tracking_pb2.TrackRequest(open=msg)]), metadata=AUTH,
                            timeout=60))
    return err.value


def _abandoned_session(stack: Stack, case: Path, frames: list[np.ndarray],
                       patient: str) -> str:
    """A session whose client went away after 6 frames without closing it."""
    k, fps = read_camera(case / "camera.json")
    open_msg = tracking_pb2.OpenSession(patient_id=patient, camera=wire.intrinsics_to_proto(k),
                                        fps=fps, options=tracking_pb2.SessionOptions(
                                            semantic_schedule="replay", backpressure="wait"))
    sent = threading.Event()

    def requests() -> Iterator[tracking_pb2.TrackRequest]:
        yield tracking_pb2.TrackRequest(open=open_msg)
        for i in range(6):
            yield tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
                image=wire.encode_image(frames[i], "raw"), index=i, timestamp=i / fps))
        sent.wait(60)
    with grpc.insecure_channel(stack.gateway) as ch:
        call = tracking_pb2_grpc.TrackerStub(ch).Track(requests(), metadata=AUTH, timeout=120)
        session_id, poses = "", 0
        for r in call:
            if r.WhichOneof("response") == "status" and not session_id:
                session_id = r.status.session_id
            if r.WhichOneof("response") == "pose":
                poses += 1
                if poses == 6:
                    break
        call.cancel()  # the client goes away
        sent.set()
    return session_id


def test_a_resume_that_cannot_be_is_told_why(stack: Stack, tracking_case: Path,
                                            frames: list[np.ndarray],
                                            uninterrupted: TrackOutcome) -> None:
    # a session closed normally has no checkpoint any more
    closed = uninterrupted.collector.session
    assert closed is not None
    e = _resume(stack, tracking_case, closed["session_id"])
    assert e.code() == grpc.StatusCode.NOT_FOUND and "closed normally" in (e.details() or "")
    e = _resume(stack, tracking_case, "0" * 32)
    assert e.code() == grpc.StatusCode.NOT_FOUND
    e = _resume(stack, tracking_case, "not-an-id")
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT

    session_id = _abandoned_session(stack, tracking_case, frames, OTHER)
    r = redis.Redis.from_url(stack.redis.url)
    key = f"breathvl:session:{session_id}"
    deadline = time.monotonic() + 30  # it notices the cancelled stream within 0.5 s, idle
    while not r.exists(key) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert r.exists(key)
    assert 0 < r.ttl(key) <= 900
    data = r.hget(key, "data")
    assert data is not None and len(data) < 64 * 1024  # state, not frames
    # another patient's id, or a setting that differs, is refused
    e = _resume(stack, tracking_case, session_id, patient=PATIENT)
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "patient" in (e.details() or "")
    e = _resume(stack, tracking_case, session_id, patient=OTHER, fps=99.0)
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "fps" in (e.details() or "")
    # its map is deleted: the session cannot be resumed, and the client is told why
    MapStore(r).delete(OTHER)
    e = _resume(stack, tracking_case, session_id, patient=OTHER)
    assert e.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "no longer stored" in (e.details() or "")
