"""``BREATHVL_MAX_SESSIONS``: the gateway refuses a ``Track`` session beyond the limit
with ``RESOURCE_EXHAUSTED``, the refusals cost the running sessions nothing, and a
slot comes back when a session ends, normally or by the client going away.

One stack for the module (redis-server, perception, registration and the gateway
with ``BREATHVL_MAX_SESSIONS=2``; no vlm: the sessions use ``fam``, no semantic loop)
and the shared phantom case (seed 11, 45 frames). Runs in about a minute on 2 cores.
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
from tests.stack.services import TOKEN, Stack, start_stack

pytestmark = pytest.mark.slow
PATIENT = "phantom-11"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
LIMIT = 2
OPEN_TIMEOUT_S = 3.0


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
    """One ``Track`` call in a thread: its responses go to ``seen``; ``opened`` is set
    on the ``ready`` status; ``error`` holds the RpcError that ended it, if any."""

    def __init__(self, stack: Stack, reqs: Iterator[tracking_pb2.TrackRequest]) -> None:
        self.channel = grpc.insecure_channel(stack.gateway)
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


def refused(stack: Stack, reqs: list[tracking_pb2.TrackRequest]) -> grpc.RpcError:
    with grpc.insecure_channel(stack.gateway) as ch:
        with pytest.raises(grpc.RpcError) as err:
            list(tracking_pb2_grpc.TrackerStub(ch).Track(iter(reqs[:3]), metadata=AUTH,
                                                         timeout=60))
    return err.value


def held(stack: Stack, reqs: list[tracking_pb2.TrackRequest], gate: threading.Event,
         deadline_s: float = 60.0) -> Stream:
    """A session that is open (its ``ready`` status came) and sends its frames from 0
    once ``gate`` is set; retried while it is refused, up to ``deadline_s``: the
    server gives a slot back after the client's side of a cancelled call has ended."""
    end = time.monotonic() + deadline_s
    while True:
        s = Stream(stack, gated(reqs, {0: gate}))
        assert s.opened.wait(120)
        if s.error is None:
            return s
        s.join()
        if s.error.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > end:
            raise s.error
        time.sleep(0.2)


def assert_every_slot_comes_back(stack: Stack, requests: list[tracking_pb2.TrackRequest],
                                 deadline_s: float = 60.0) -> None:
    """LIMIT sessions at once are accepted (each retried while refused, up to
    ``deadline_s``) and each gets its poses: every slot is free again."""
    go = threading.Event()
    again = [held(stack, requests[:4], go, deadline_s) for _ in range(LIMIT)]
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
    a = Stream(stack, gated(requests, {30: refusals_done}))
    b = Stream(stack, gated(requests, {30: refusals_done, n - 5: b_may_end}))
    try:
        assert a.opened.wait(120) and b.opened.wait(120)
        assert a.error is None and b.error is None
        a.wait_pose(5)
        b.wait_pose(5)
        # the third session, then rapid further tries, one after another and at once
        first = refused(stack, requests)
        assert first.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "BREATHVL_MAX_SESSIONS=2" in (first.details() or ""), first.details()
        codes = [refused(stack, requests).code() for _ in range(6)]
        burst: list[grpc.StatusCode] = []
        threads = [threading.Thread(target=lambda: burst.append(refused(stack, requests).code()))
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
    streams = [Stream(stack, gated(requests, {10: never})) for _ in range(LIMIT)]
    try:
        for s in streams:
            assert s.opened.wait(120) and s.error is None
            s.wait_pose(9)  # mid-stream, the next frame never comes
        assert refused(stack, requests).code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        for s in streams:
            s.call.cancel()  # the client disconnects abruptly
            s.join()
            assert s.error is not None and s.error.code() == grpc.StatusCode.CANCELLED
        assert_every_slot_comes_back(stack, requests)
    finally:
        never.set()
        for s in streams:
            s.join()


def test_a_client_that_goes_away_before_opening_gives_its_slot_back(
        stack: Stack, requests: list[tracking_pb2.TrackRequest]) -> None:
    """A slot is taken when the stream starts, before OpenSession is read; a client
    that connects and vanishes without a word gives it back."""
    never = threading.Event()

    def silent() -> Iterator[tracking_pb2.TrackRequest]:
        never.wait(120)
        yield from ()

    streams = [Stream(stack, silent()) for _ in range(LIMIT)]
    try:
        # the silent streams hold both slots once the server has started them
        end = time.monotonic() + 60
        while True:
            with grpc.insecure_channel(stack.gateway) as ch:
                try:
                    list(tracking_pb2_grpc.TrackerStub(ch).Track(
                        iter(requests[:1]), metadata=AUTH, timeout=60))
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e
                    break
            assert time.monotonic() < end, "the silent streams never took the slots"
            time.sleep(0.1)
        for s in streams:
            s.call.cancel()
            s.join()
        assert_every_slot_comes_back(stack, requests)
    finally:
        never.set()
        for s in streams:
            s.join()


def test_streams_that_never_open_are_cancelled_and_free_their_slots(
        stack: Stack, requests: list[tracking_pb2.TrackRequest]) -> None:
    """Idle connections cannot hold the slots: a stream whose OpenSession has not come
    within BREATHVL_OPEN_TIMEOUT_S is cancelled by the gateway, with no client action."""
    never = threading.Event()

    def silent() -> Iterator[tracking_pb2.TrackRequest]:
        never.wait(120)
        yield from ()

    streams = [Stream(stack, silent()) for _ in range(LIMIT)]
    try:
        for s in streams:  # the gateway ends them by itself, well before the 120 s
            s.thread.join(OPEN_TIMEOUT_S + 30)
            assert not s.thread.is_alive(), "an idle stream was not cancelled"
            assert s.error is not None and s.error.code() == grpc.StatusCode.CANCELLED, s.error
        assert_every_slot_comes_back(stack, requests, deadline_s=10)
    finally:
        never.set()
        for s in streams:
            s.join()
