"""Fuzzing the ``Track`` stream against a real stack: redis-server, the perception,
registration and vlm services and the gateway as processes on loopback.

Requests go as bytes on a raw channel (``stream_stream`` with an identity serializer),
so that messages that do not parse can be sent too. What is checked:
- every bad frame gets a ``FrameError`` naming the problem, and the frame after it
  still gets its ``PoseUpdate``;
- every bad session open ends the stream with INVALID_ARGUMENT naming the field;
- a seeded random fuzz of ``TrackRequest`` field values (bounded count and time)
  answers every request with a pose or a ``FrameError``, never an ended stream;
- a well-behaved session streaming beside all of it gets every one of its poses, and
  the gateway is alive and ready at the end.

The map is the Y airway of tests/conftest.py (no phantom to generate); the frames are
200x200 noise for the default bronchoscope. The requests, how they are sent and the
seeded random ones are tests/stack/track_requests.py. About 40-60 s on 2 cores.
"""

from __future__ import annotations

import math
import queue
import random
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import grpc
import httpx
import numpy as np
import pytest
import redis

from breathvl.airway.map import AirwayMap
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common import wire
from services.common.grpc_server import MAX_MESSAGE_BYTES
from services.common.maps import MapStore
from tests.conftest import y_mesh, y_tree
from tests.stack.services import Stack, start_stack
from tests.stack.track_requests import (
    GOOD,
    INT64_MAX,
    JPEG,
    PATIENT,
    PNG,
    RNG,
    UINT64_MAX,
    Request,
    Result,
    answers,
    camera,
    encoded,
    frame_request,
    frame_with_int64_index,
    imencode,
    open_request,
    png_claiming,
    random_frame,
    random_open,
    raw,
    track,
    waiting_open,
    with_start,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = start_stack(tmp_path_factory.mktemp("stack"))
    try:
        MapStore(redis.Redis.from_url(s.redis.url)).put(
            PATIENT, AirwayMap(y_mesh(), y_tree(), {"source": "tests/conftest.py"}),
            "mesh+centerline")
        yield s
    finally:
        s.stop()


# -- a well-behaved session beside the fuzz ---------------------------------------------
@dataclass
class Bystander:
    stop: threading.Event = field(default_factory=threading.Event)
    sent: list[int] = field(default_factory=list)
    result: Result = field(default_factory=Result)
    thread: threading.Thread | None = None


@pytest.fixture(scope="module", autouse=True)
def bystander(stack: Stack) -> Iterator[Bystander]:
    """A live session of paced frames (10 fps, at most 2000) for the module's whole
    run; :func:`test_a_concurrent_session_gets_every_pose_and_the_gateway_lives`
    checks what it got."""
    b = Bystander()
    frame = np.ascontiguousarray(GOOD[::-1])

    def requests() -> Iterator[Request]:
        yield open_request(backpressure="wait")
        for i in range(2000):
            if b.stop.is_set():
                return
            b.sent.append(i)
            yield frame_request(i, wire.encode_image(frame, "jpeg"))
            time.sleep(0.1)

    def run() -> None:  # the call lasts as long as the module (on a loaded machine too)
        b.result = track(stack, requests(), timeout_s=3600.0)

    b.thread = threading.Thread(target=run, name="bystander", daemon=True)
    b.thread.start()
    yield b
    b.stop.set()
    b.thread.join(120)


# -- bad frames -------------------------------------------------------------------------

# (what, the request's image or whole frame request at index i, words in the error)
BAD_FRAMES: list[tuple[str, Callable[[int], Request], str]] = [
    ("truncated JPEG", lambda i: frame_request(i, encoded(JPEG[:len(JPEG) // 2])),
     "decodable"),
    ("JPEG without its last bytes", lambda i: frame_request(i, encoded(JPEG[:-2])),
     "decodable"),
    ("JPEG header only", lambda i: frame_request(i, encoded(JPEG[:120])), "decodable"),
    ("truncated PNG", lambda i: frame_request(i, encoded(PNG[:len(PNG) // 2])),
     "decodable"),
    ("PNG signature only", lambda i: frame_request(i, encoded(PNG[:8])), "decodable"),
    ("random bytes", lambda i: frame_request(i, encoded(RNG.bytes(5000))), "decodable"),
    ("BMP, not JPEG or PNG", lambda i: frame_request(i, encoded(imencode(".bmp", GOOD))),
     "decodable"),
    ("empty encoded", lambda i: frame_request(i, encoded(b"")), "empty"),
    ("no image", lambda i: tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(index=i)),
     "no image data"),
    ("PNG claiming 100000x100000 px",
     lambda i: frame_request(i, encoded(png_claiming(100_000, 100_000))), "invalid size"),
    ("PNG claiming 30000x30000 px (a decompression bomb)",
     lambda i: frame_request(i, encoded(png_claiming(30_000, 30_000))), "invalid size"),
    ("PNG claiming 0x0 px", lambda i: frame_request(i, encoded(png_claiming(0, 0))),
     "invalid size"),
    ("JPEG of 4096x4096 px", lambda i: frame_request(i, encoded(imencode(
        ".jpg", np.zeros((4096, 4096, 3), np.uint8)))), "4096x4096 px but the camera is 200x200"),
    ("PNG of 640x480 px", lambda i: frame_request(i, encoded(imencode(
        ".png", np.zeros((480, 640, 3), np.uint8)))), "640x480 px but the camera is 200x200"),
    ("raw of 300x300 px", lambda i: frame_request(i, raw(300, 300, bytes(300 * 300 * 3))),
     "300x300 px but the camera is 200x200"),
    ("raw claiming 2**32-1 px square", lambda i: frame_request(
        i, raw(2**32 - 1, 2**32 - 1, b"")), "invalid size"),
    ("raw claiming 0x200 px", lambda i: frame_request(i, raw(0, 200, b"")), "invalid size"),
    ("raw one byte short", lambda i: frame_request(i, raw(200, 200, GOOD.tobytes()[:-1])),
     "RGB bytes"),
    ("raw one byte over", lambda i: frame_request(i, raw(200, 200, GOOD.tobytes() + b"x")),
     "RGB bytes"),
    ("raw without bytes", lambda i: frame_request(i, raw(200, 200, b"")), "RGB bytes"),
    ("raw grayscale bytes", lambda i: frame_request(i, raw(200, 200, GOOD[..., 0].tobytes())),
     "RGB bytes"),
    ("raw float32 RGB", lambda i: frame_request(i, raw(200, 200, GOOD.astype(
        np.float32).tobytes())), "RGB bytes"),
    ("raw near gRPC's message limit", lambda i: frame_request(
        i, raw(200, 200, bytes(MAX_MESSAGE_BYTES - 4096))), "RGB bytes"),
    ("encoded near gRPC's message limit", lambda i: frame_request(
        i, encoded(b"\xff\xd8" + bytes(MAX_MESSAGE_BYTES - 4096))), "decodable"),
    ("index 2**63", lambda i: frame_request(2**63), "too large"),
    ("index 2**64-1", lambda i: frame_request(UINT64_MAX), "too large"),
    ("index -1 as an int64 varint", lambda i: frame_with_int64_index(-1), "too large"),
    ("NaN timestamp", lambda i: frame_request(i, timestamp=math.nan), "timestamp"),
    ("+inf timestamp", lambda i: frame_request(i, timestamp=math.inf), "timestamp"),
    ("-inf timestamp", lambda i: frame_request(i, timestamp=-math.inf), "timestamp"),
    ("repeated index", lambda i: frame_request(i - 1), "must be greater"),
    ("index 0 again", lambda i: frame_request(0), "must be greater"),
    ("bytes that are no protobuf", lambda i: b"\xff\xff\xff\xff", "does not parse"),
    ("a truncated TrackRequest", lambda i: frame_request(i).SerializeToString()[:-7],
     "does not parse"),
]
# requests that are not frames: (what, request, code: words), answered as frame 0
NOT_FRAMES: list[tuple[str, Request, str]] = [
    ("empty TrackRequest", tracking_pb2.TrackRequest(), "BAD_REQUEST: a TrackRequest with "
                                                        "neither open nor frame"),
    ("a second OpenSession", waiting_open(), "BAD_REQUEST: OpenSession may be sent once"),
    ("a bad second OpenSession", open_request(camera(fx=math.nan)),
     "BAD_REQUEST: OpenSession may be sent once"),
]
# frames that are unusual but valid: each is tracked
ODD_BUT_VALID: list[tuple[str, Callable[[int], Request]]] = [
    ("16-bit PNG", lambda i: frame_request(i, encoded(imencode(
        ".png", GOOD.astype(np.uint16) * 257)))),
    ("grayscale PNG", lambda i: frame_request(i, encoded(imencode(".png", GOOD[..., 0])))),
    ("RGBA PNG", lambda i: frame_request(i, encoded(imencode(
        ".png", cv2.cvtColor(GOOD, cv2.COLOR_RGB2RGBA))))),
    ("progressive JPEG", lambda i: frame_request(i, encoded(imencode(
        ".jpg", GOOD, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])))),
    ("negative timestamp", lambda i: frame_request(i, timestamp=-12.5)),
    ("a jump in the index", lambda i: frame_request(i + 1000)),
]


def test_every_bad_frame_gets_a_bad_frame_error_and_the_next_frame_its_pose(
        stack: Stack) -> None:
    requests: list[Request] = [waiting_open(), frame_request(0)]
    # (what, "pose" or "error", frame, "CODE: words" of an error)
    expected: list[tuple[str, str, int, str]] = [("first", "pose", 0, "")]
    index = 0
    for what, make, words in BAD_FRAMES:
        bad = make(index + 1)
        if isinstance(bad, tracking_pb2.TrackRequest):
            bad_index = int(bad.frame.index)
        else:  # a malformed message is answered as frame 0; the int64 -1 is 2**64-1
            bad_index = 0 if "does not parse" in words else UINT64_MAX
        requests.append(bad)
        expected.append((what, "error", bad_index, f"BAD_FRAME: {words}"))
        index += 2
        requests.append(frame_request(index))
        expected.append((f"after {what}", "pose", index, ""))
    for what, bad, words in NOT_FRAMES:
        requests.append(bad)
        expected.append((what, "error", 0, words))
        index += 1
        requests.append(frame_request(index))
        expected.append((f"after {what}", "pose", index, ""))
    for what, make in ODD_BUT_VALID:
        req = make(index + 1)
        assert isinstance(req, tracking_pb2.TrackRequest)
        index = int(req.frame.index)
        requests.append(req)
        expected.append((what, "pose", index, ""))
    requests.append(frame_request(INT64_MAX))  # the largest index there is
    expected.append(("index 2**63-1", "pose", INT64_MAX, ""))

    result = track(stack, requests)
    assert result.code is None, (result.code, result.details)
    got = answers(result)
    assert len(got) == len(expected), got
    for (kind, frame, text), (what, want_kind, want_frame, want) in zip(got, expected,
                                                                       strict=True):
        assert (kind, frame) == (want_kind, want_frame), (what, kind, frame, text)
        code, words = want.split(": ", 1) if want else ("", "")
        assert text.startswith(code) and words in text, (what, text)
    closed = result.of("status")[-1]
    assert closed.state == "closed"
    assert closed.frames_rejected == len(BAD_FRAMES) + len(NOT_FRAMES)
    assert closed.frames_tracked == sum(k == "pose" for _, k, _, _ in expected)


def test_a_message_over_the_limit_ends_only_its_own_stream_with_resource_exhausted(
        stack: Stack) -> None:
    """gRPC refuses a message beyond MAX_MESSAGE_BYTES before the gateway sees it: the
    call ends (the frames before it were answered), the gateway goes on (the last test)."""
    posed = threading.Event()

    def requests() -> Iterator[Request]:
        yield waiting_open()
        yield frame_request(0)
        posed.wait(60)
        yield frame_request(1, encoded(bytes(MAX_MESSAGE_BYTES + 16)))

    def on_response(r: tracking_pb2.TrackResponse) -> None:
        if r.HasField("pose"):
            posed.set()

    result = track(stack, requests(), on_response=on_response)
    assert result.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "larger than max" in result.details
    assert [a[:2] for a in answers(result)] == [("pose", 0)]


# -- bad session opens ------------------------------------------------------------------
BAD_OPENS: list[tuple[str, list[Request], str]] = [
    ("fx NaN", [open_request(camera(fx=math.nan))], "fx=nan"),
    ("cy +inf", [open_request(camera(cy=math.inf))], "cy=inf"),
    ("fy negative", [open_request(camera(fy=-5.0))], "fy"),
    ("fx zero", [open_request(camera(fx=0.0))], "fx"),
    ("fx tiny", [open_request(camera(fx=1e-300, fy=1e-300))], "fx"),
    ("fx huge", [open_request(camera(fx=1e300))], "fx"),
    ("normalized intrinsics", [open_request(camera(fx=0.9, fy=0.9, cx=0.5, cy=0.5))],
     "not normalized"),
    ("cx negative", [open_request(camera(cx=-1e6))], "cx"),
    ("cy beyond the image", [open_request(camera(cy=1e30))], "cy"),
    ("width zero", [open_request(camera(width=0))], "too small"),
    ("1x1 px", [open_request(camera(width=1, height=1, cx=0.5, cy=0.5, fx=1.0, fy=1.0))],
     "too small"),
    ("2**32-1 px square", [open_request(camera(width=2**32 - 1, height=2**32 - 1))],
     "too large"),
    ("distortion NaN", [open_request(camera(distortion=[math.nan] * 5))], "distortion"),
    ("distortion absurd", [open_request(camera(distortion=[1e30, -1e30, 1e30, 1e30, 1e30]))],
     "distortion"),
    ("distortion of 3", [open_request(camera(distortion=[0.1, 0.1, 0.1]))], "5 coefficients"),
    ("no camera", [tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=PATIENT, fps=15.0))], "camera"),
    ("fps NaN", [open_request(fps=math.nan)], "fps"),
    ("fps zero", [open_request(fps=0.0)], "fps"),
    ("fps negative", [open_request(fps=-15.0)], "fps"),
    ("fps +inf", [open_request(fps=math.inf)], "fps"),
    ("fps absurd", [open_request(fps=1e9)], "fps"),
    ("patient id a path", [open_request(patient="../etc/passwd")], "patient"),
    ("patient id empty", [open_request(patient="")], "patient"),
    ("method unknown", [open_request(method="magic")], "method"),
    ("backpressure unknown", [open_request(backpressure="sometimes")], "backpressure"),
    ("schedule unknown", [open_request(semantic_schedule="never")], "semantic_schedule"),
    ("optimizer unknown", [open_request(optimizer="guess")], "optimizer"),
    ("max_pending_frames absurd", [open_request(max_pending_frames=2**32 - 1)],
     "max_pending_frames"),
    ("max_evaluations absurd", [open_request(max_evaluations=2**32 - 1)], "max_evaluations"),
    ("start branch unknown", [with_start(branch=tracking_pb2.BranchStart(branch="RB1"))],
     "start.branch: start branch 'RB1' is not in the map"),
    ("start branch empty", [with_start(branch=tracking_pb2.BranchStart(insertion_depth=0.5))],
     "start.branch: the branch name is empty"),
    ("start depth NaN", [with_start(branch=tracking_pb2.BranchStart(
        branch="RMB", insertion_depth=math.nan))], "start.branch: insertion_depth"),
    ("start depth beyond 1", [with_start(branch=tracking_pb2.BranchStart(
        branch="RMB", insertion_depth=1.0001))], "start.branch: insertion_depth"),
    ("start pose zero quaternion", [with_start(pose=common_pb2.Pose())], "start.pose"),
    ("start pose infinite", [with_start(pose=common_pb2.Pose(
        position=common_pb2.Vec3(x=math.inf), orientation=common_pb2.Quaternion(w=1.0)))],
     "start.pose"),
    ("start with neither", [with_start()], "start: set branch"),
    ("frames before the open", [frame_request(0), waiting_open()], "must be OpenSession"),
    ("an empty first request", [tracking_pb2.TrackRequest(), waiting_open()],
     "must be OpenSession"),
    ("bytes that are no protobuf first", [b"\x08\xff", waiting_open()], "does not parse"),
    ("an empty stream", [], "empty stream"),
]


@pytest.mark.parametrize("requests, words", [pytest.param(r, w, id=what)
                                             for what, r, w in BAD_OPENS])
def test_a_bad_session_open_ends_the_stream_with_invalid_argument_naming_it(
        stack: Stack, requests: list[Request], words: str) -> None:
    then = [frame_request(0)] if requests else []  # a frame the session would track
    result = track(stack, [*requests, *then])
    assert result.code == grpc.StatusCode.INVALID_ARGUMENT, (result.code, result.details)
    assert words in result.details
    assert result.responses == [], "nothing was answered before the refusal"


# -- seeded random fuzz -----------------------------------------------------------------

def test_random_requests_each_get_a_pose_or_a_frame_error_and_the_stream_goes_on(
        stack: Stack, record_property: Callable[[str, object], None]) -> None:
    """One session, lock-step: a random request, its answer, a good frame, its pose.
    At most 120 random requests, and no more after 30 s once 40 have been sent."""
    rng = random.Random(18)
    answered: queue.Queue[tracking_pb2.TrackResponse] = queue.Queue()
    log: list[tuple[str, str, str]] = []  # (what was sent, the answer, its text)
    deadline = time.monotonic() + 30.0

    def next_answer() -> tracking_pb2.TrackResponse:
        while True:
            r = answered.get(timeout=60)
            if r.WhichOneof("response") in ("pose", "error"):
                return r

    def requests() -> Iterator[Request]:
        yield waiting_open()
        last = 0
        yield frame_request(last)
        assert next_answer().WhichOneof("response") == "pose"
        for _ in range(120):
            if len(log) >= 40 and time.monotonic() > deadline:
                return
            bad = random_frame(rng, last)
            yield bad
            r = next_answer()
            what = ("bytes" if isinstance(bad, bytes) else bad.WhichOneof("request") or "empty")
            if r.WhichOneof("response") == "pose":
                assert isinstance(bad, tracking_pb2.TrackRequest) and what == "frame"
                assert r.pose.frame == bad.frame.index > last
                last = int(r.pose.frame)
                log.append((what, "pose", ""))
            else:
                log.append((what, r.error.code, r.error.message))
            last += 1
            yield frame_request(last)
            good = next_answer()
            assert (good.WhichOneof("response"), good.pose.frame) == ("pose", last), good

    result = track(stack, requests(), on_response=answered.put)
    assert result.code is None, (result.code, result.details, log[-3:])
    assert result.of("status")[-1].state == "closed"
    record_property("random_requests", len(log))  # in --junitxml, for the figures
    assert len(log) >= 40, "the fuzz ran at least 40 random requests"
    for what, code, message in log:
        if code != "pose":
            assert code == ("BAD_FRAME" if what in ("frame", "bytes") else "BAD_REQUEST"), (
                what, code, message)
            assert message, (what, code)


def test_random_session_opens_open_or_end_with_a_named_status(
        stack: Stack, record_property: Callable[[str, object], None]) -> None:
    """30 random OpenSession messages: each opens a session that tracks a frame, or
    ends the stream with INVALID_ARGUMENT or NOT_FOUND and a message."""
    rng = random.Random(1818)
    outcomes: list[str] = []
    for _ in range(30):
        req = random_open(rng)
        result = track(stack, [req, frame_request(0)])
        if result.code is None:
            assert [a[:2] for a in answers(result)] in ([("pose", 0)], [("error", 0)]), (
                req, answers(result))
            outcomes.append("opened")
        else:
            assert result.code in (grpc.StatusCode.INVALID_ARGUMENT,
                                   grpc.StatusCode.NOT_FOUND), (req, result.code,
                                                                result.details)
            assert result.details, req
            outcomes.append(result.code.name)
    record_property("random_opens", {k: outcomes.count(k) for k in set(outcomes)})
    assert "INVALID_ARGUMENT" in outcomes


# -- at the end -------------------------------------------------------------------------
def test_a_concurrent_session_gets_every_pose_and_the_gateway_lives(
        stack: Stack, bystander: Bystander, tmp_path: Path) -> None:
    """Last in the module: the well-behaved session that streamed beside every test
    above got a pose for each frame it sent, in order; the gateway process is alive,
    and ready."""
    time.sleep(1.0)
    bystander.stop.set()
    assert bystander.thread is not None
    bystander.thread.join(120)
    result = bystander.result
    assert result.code is None, (result.code, result.details)
    assert [a[:2] for a in answers(result)] == [("pose", i) for i in bystander.sent]
    assert len(bystander.sent) >= 10
    closed = result.of("status")[-1]
    assert (closed.state, closed.frames_tracked, closed.frames_rejected,
            closed.frames_dropped) == ("closed", len(bystander.sent), 0, 0)
    gateway = stack.service("gateway")
    assert gateway.proc is not None and gateway.proc.poll() is None, "the gateway is alive"
    r = httpx.get(f"{stack.rest}/readyz", timeout=10)
    assert r.status_code == 200 and r.json()["status"] == "ready", r.text
    checks = r.json()["checks"]
    assert all(checks[n] == "ok" for n in ("redis", "perception", "registration", "vlm")), r.text
    log = gateway.log.read_text()
    assert "Exception iterating responses" not in log
    assert "Exception deserializing request" not in log
