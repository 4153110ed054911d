"""``BREATHVL_MAX_SESSIONS``: the gateway refuses a ``Track`` session beyond the limit
with ``RESOURCE_EXHAUSTED``, the refusals cost the running sessions nothing, and a
slot comes back when a session ends, normally or by the client going away.

One stack for the module (redis-server, perception, registration and the gateway
with ``BREATHVL_MAX_SESSIONS=2``; no vlm: the sessions use ``fam``, no semantic loop)
and the shared phantom case (seed 11, 45 frames). Its gateway waits
``OPEN_TIMEOUT_S`` (longer than any test here) for a stream's OpenSession, so that a
silent stream holds its slot until its client goes, however loaded the machine is;
the gateway's own cancelling of idle streams is tested on a second gateway with
``IDLE_OPEN_TIMEOUT_S``. Runs in about a minute on 2 cores.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest

from breathvl.io.case import read_camera
from breathvl.io.video import read_frames
from breathvl_wire.v1 import tracking_pb2, tracking_pb2_grpc
from services.common import wire
from tests.stack.processes import ServiceProcess, free_port
from tests.stack.services import TOKEN, Stack, start_stack

pytestmark = pytest.mark.slow
PATIENT = "phantom-11"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
LIMIT = 2
OPEN_TIMEOUT_S = 600.0
IDLE_OPEN_TIMEOUT_S = 3.0


@pytest.fixture(scope="module")
def stack(tracking_case: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = start_stack(tmp_path_factory.mktemp("stack"), names=("perception", "registration"))
    try:
        gateway = s.service("gateway")
        gateway.env = dict(gateway.env, BREATHVL_MAX_SESSIONS=str(LIMIT),
                           BREATHVL_OPEN_TIMEOUT_S=str(OPEN_TIMEOUT_S))
        gateway.start()
        s.put_case_map(PATIENT, tracking_case)
        yield s
    finally:
        s.stop()


@pytest.fixture
def idle_gateway(stack: Stack, tmp_path: Path) -> Iterator[str]:
    """A second gateway on the stack (its Redis, perception and registration), with
    the same limit and ``BREATHVL_OPEN_TIMEOUT_S=IDLE_OPEN_TIMEOUT_S``: its target."""
    ports = {"grpc": free_port(), "rest": free_port()}
    env = dict(stack.env(), BREATHVL_GRPC_PORT=str(ports["grpc"]),
               BREATHVL_REST_PORT=str(ports["rest"]), BREATHVL_DATA_DIR=str(tmp_path / "data"),
               BREATHVL_MAX_SESSIONS=str(LIMIT), BREATHVL_OPEN_TIMEOUT_S=str(IDLE_OPEN_TIMEOUT_S))
    gw = ServiceProcess("gateway", env, tmp_path / "logs",
                        grpc_target=f"127.0.0.1:{ports['grpc']}",
                        http_url=f"http://127.0.0.1:{ports['rest']}/healthz").start()
    try:
        yield f"127.0.0.1:{ports['grpc']}"
    finally:
        gw.kill()  # nothing to drain: saves its shutdown's 2 s of grace


@pytest.fixture(scope="module")
def requests(tracking_case: Path) -> list[tracking_pb2.TrackRequest]:
    """OpenSession (fam, back-pressure ``wait``: every frame is owed a pose) and the
    case's 45 frames, raw."""
    k, fps = read_camera(tracking_case / "camera.json")
    reqs = [tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=PATIENT, camera=wire.intrinsics_to_proto(k), fps=fps, method="fam",
        options=tracking_pb2.SessionOptions(backpressure="wait")))]
    for i, f in enumerate(read_frames(tracking_case / "video.mp4")):
        reqs.append(tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
            image=wire.encode_image(np.asarray(f), "raw"), index=i, timestamp=i / fps)))
    return reqs


def gated(reqs: list[tracking_pb2.TrackRequest], gates: dict[int, threading.Event]
          ) -> Iterator[tracking_pb2.TrackRequest]:
    """``reqs`` in order; before frame i, wait for ``gates[i]``."""
    for r in reqs:
        if r.WhichOneof("request") == "frame" and r.frame.index in gates:
            assert gates[r.frame.index].wait(120), f"gate before frame {r.frame.index}"
        yield r


class Stream:
    """One ``Track`` call to the gateway at ``target`` in a thread: its responses go to
    ``responses``; ``opened`` is set on the ``ready`` status (or when the call ended);
    ``error`` holds the RpcError that ended it, if any."""

    def __init__(self, target: str, reqs: Iterator[tracking_pb2.TrackRequest]) -> None:
        self.channel = grpc.insecure_channel(target)
        self.call = tracking_pb2_grpc.TrackerStub(self.channel).Track(
            reqs, metadata=AUTH, timeout=300)
        self.responses: list[tracking_pb2.TrackResponse] = []
        self.opened = threading.Event()
        self.poses: queue.Queue[int] = queue.Queue()
        self.error: grpc.RpcError | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            for r in self.call:
                self.responses.append(r)
                if r.WhichOneof("response") == "status" and r.status.state == "ready":
                    self.opened.set()
                if r.WhichOneof("response") == "pose":
                    self.poses.put(r.pose.frame)
        except grpc.RpcError as e:
            self.error = e
        finally:
            self.opened.set()
            self.channel.close()

    def wait_pose(self, frame: int) -> None:
        while self.poses.get(timeout=120) < frame:
            pass

    def join(self) -> None:
        self.thread.join(180)
        assert not self.thread.is_alive(), "the stream did not end"

    def kinds(self, kind: str) -> list:
        return [getattr(r, kind) for r in self.responses if r.WhichOneof("response") == kind]


def refused(target: str, reqs: list[tracking_pb2.TrackRequest]) -> grpc.RpcError:
    with grpc.insecure_channel(target) as ch:
        with pytest.raises(grpc.RpcError) as err:
            list(tracking_pb2_grpc.TrackerStub(ch).Track(iter(reqs[:3]), metadata=AUTH,
                                                         timeout=60))
    return err.value


def held(target: str, reqs: list[tracking_pb2.TrackRequest], gate: threading.Event,
         deadline_s: float = 60.0) -> Stream:
    """A session that is open (its ``ready`` status came) and sends its frames from 0
    once ``gate`` is set; retried while it is refused, up to ``deadline_s``: the
    server gives a slot back after the client's side of a cancelled call has ended."""
    end = time.monotonic() + deadline_s
    while True:
        s = Stream(target, gated(reqs, {0: gate}))
        assert s.opened.wait(120)
        if s.error is None:
            return s
        s.join()
        if s.error.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > end:
            raise s.error
        time.sleep(0.2)


def assert_every_slot_comes_back(target: str, requests: list[tracking_pb2.TrackRequest],
                                 deadline_s: float = 60.0) -> None:
    """LIMIT sessions at once are accepted (each retried while refused, up to
    ``deadline_s``) and each gets its poses: every slot is free again."""
    go = threading.Event()
    again = [held(target, requests[:4], go, deadline_s) for _ in range(LIMIT)]
    go.set()
    for s in again:
        s.join()
        assert s.error is None, s.error
        assert [p.frame for p in s.kinds("pose")] == [0, 1, 2]


def assert_owed_every_pose(s: Stream, frames: int) -> None:
    assert s.error is None, s.error
    assert s.kinds("error") == [], "no frame error, no drop"
    assert [p.frame for p in s.kinds("pose")] == list(range(frames)), "every pose, in order"
    last = s.kinds("status")[-1]
    assert last.state == "closed"
    assert (last.frames_tracked, last.frames_dropped, last.frames_rejected) == (frames, 0, 0)


def test_a_session_beyond_the_limit_is_refused_and_the_running_ones_lose_nothing(
        stack: Stack, requests: list[tracking_pb2.TrackRequest]) -> None:
    n = len(requests) - 1
    refusals_done, b_may_end = threading.Event(), threading.Event()
    a = Stream(stack.gateway, gated(requests, {30: refusals_done}))
    b = Stream(stack.gateway, gated(requests, {30: refusals_done, n - 5: b_may_end}))
    try:
        assert a.opened.wait(120) and b.opened.wait(120)
        assert a.error is None and b.error is None
        a.wait_pose(5)
        b.wait_pose(5)
        # the third session, then rapid further tries, one after another and at once
        first = refused(stack.gateway, requests)
        assert first.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "BREATHVL_MAX_SESSIONS=2" in (first.details() or ""), first.details()
        codes = [refused(stack.gateway, requests).code() for _ in range(6)]
        burst: list[grpc.StatusCode] = []
        threads = [threading.Thread(target=lambda: burst.append(refused(stack.gateway, requests).code()))
                   for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert codes + burst == [grpc.StatusCode.RESOURCE_EXHAUSTED] * 12
        refusals_done.set()
        a.join()
        assert_owed_every_pose(a, n)
        # a's slot is free once its stream has ended: a new session is accepted
        with grpc.insecure_channel(stack.gateway) as ch:
            c = list(tracking_pb2_grpc.TrackerStub(ch).Track(iter(requests[:4]), metadata=AUTH,
                                                             timeout=120))
        assert [r.pose.frame for r in c if r.WhichOneof("response") == "pose"] == [0, 1, 2]
    finally:
        refusals_done.set()
        b_may_end.set()
        a.join()
        b.join()
    assert_owed_every_pose(b, n)


def test_a_client_that_goes_away_gives_its_slot_back(
        stack: Stack, requests: list[tracking_pb2.TrackRequest]) -> None:
    never = threading.Event()
    streams = [Stream(stack.gateway, gated(requests, {10: never})) for _ in range(LIMIT)]
    try:
        for s in streams:
            assert s.opened.wait(120) and s.error is None
            s.wait_pose(9)  # mid-stream, the next frame never comes
        assert refused(stack.gateway, requests).code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        for s in streams:
            s.call.cancel()  # the client disconnects abruptly
            s.join()
            assert s.error is not None and s.error.code() == grpc.StatusCode.CANCELLED
        assert_every_slot_comes_back(stack.gateway, requests)
    finally:
        never.set()
        for s in streams:
            s.join()


def silent(never: threading.Event) -> Iterator[tracking_pb2.TrackRequest]:
    """A stream's requests that never come (until ``never`` is set, 120 s at most)."""
    never.wait(120)
    yield from ()


def test_a_client_that_goes_away_before_opening_gives_its_slot_back(
        stack: Stack, requests: list[tracking_pb2.TrackRequest]) -> None:
    """A slot is taken when the stream starts, before OpenSession is read; a client
    that connects and vanishes without a word gives it back. (The module's gateway
    would cancel a silent stream only after OPEN_TIMEOUT_S: here its client goes.)"""
    never = threading.Event()
    streams = [Stream(stack.gateway, silent(never)) for _ in range(LIMIT)]
    try:
        # the silent streams hold both slots once the server has started them; a probe
        # holds a slot while it runs, and a silent stream that came then was refused:
        # it is started again
        end = time.monotonic() + 120
        while True:
            for i, s in enumerate(streams):
                if not s.thread.is_alive():
                    assert s.error is not None, "a silent stream ended without an error"
                    assert s.error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, s.error
                    streams[i] = Stream(stack.gateway, silent(never))
            with grpc.insecure_channel(stack.gateway) as ch:
                try:
                    list(tracking_pb2_grpc.TrackerStub(ch).Track(
                        iter(requests[:1]), metadata=AUTH, timeout=60))
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e
                    break
            assert time.monotonic() < end, "the silent streams never took the slots"
            time.sleep(0.1)
        assert all(s.thread.is_alive() for s in streams), "the silent streams hold the slots"
        for s in streams:
            s.call.cancel()
            s.join()
            assert s.error is not None and s.error.code() == grpc.StatusCode.CANCELLED, s.error
        assert_every_slot_comes_back(stack.gateway, requests)
    finally:
        never.set()
        for s in streams:
            s.join()


def test_streams_that_never_open_are_cancelled_and_free_their_slots(
        idle_gateway: str, requests: list[tracking_pb2.TrackRequest]) -> None:
    """Idle connections cannot hold the slots: a stream whose OpenSession has not come
    within BREATHVL_OPEN_TIMEOUT_S is cancelled by the gateway, with no client action."""
    never = threading.Event()
    streams = [Stream(idle_gateway, silent(never)) for _ in range(LIMIT)]
    try:
        for s in streams:  # the gateway ends them by itself, well before the 120 s
            s.thread.join(IDLE_OPEN_TIMEOUT_S + 60)
            assert not s.thread.is_alive(), "an idle stream was not cancelled"
            assert s.error is not None and s.error.code() == grpc.StatusCode.CANCELLED, s.error
        assert_every_slot_comes_back(idle_gateway, requests)
    finally:
        never.set()
        for s in streams:
            s.join()
