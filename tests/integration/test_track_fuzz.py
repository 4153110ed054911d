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
200x200 noise for the default bronchoscope. About 40-60 s on 2 cores.
"""

from __future__ import annotations

import math
import queue
import random
import struct
import threading
import time
import zlib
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
from breathvl.geometry import Intrinsics
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common import wire
from services.common.grpc_server import MAX_MESSAGE_BYTES
from services.common.maps import MapStore
from tests.conftest import y_mesh, y_tree
from tests.protos import camera_proto
from tests.stack.services import TOKEN, Stack, start_stack

pytestmark = pytest.mark.slow
PATIENT = "fuzz-y"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
K = Intrinsics.default_bronchoscope()  # 200x200
METHOD = "/breathvl.v1.Tracker/Track"
RNG = np.random.default_rng(18)
GOOD = RNG.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
INT64_MAX = 2**63 - 1
UINT64_MAX = 2**64 - 1

Request = tracking_pb2.TrackRequest | bytes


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


# -- requests ---------------------------------------------------------------------------
def camera(**fields: object) -> common_pb2.CameraIntrinsics:
    """The case's camera with ``fields`` replaced (``distortion`` a list)."""
    return camera_proto(K, **fields)


def open_request(cam: common_pb2.CameraIntrinsics | None = None, fps: float = 15.0,
                 patient: str = PATIENT, method: str = "breath-vl", **options: object
                 ) -> tracking_pb2.TrackRequest:
    msg = tracking_pb2.OpenSession(patient_id=patient, fps=fps, method=method,
                                   options=tracking_pb2.SessionOptions(**options))  # type: ignore[arg-type]
    msg.camera.CopyFrom(camera() if cam is None else cam)
    return tracking_pb2.TrackRequest(open=msg)


def waiting_open() -> tracking_pb2.TrackRequest:
    """A session that tracks every frame (the client waits instead of frames dropping)."""
    return open_request(semantic_schedule="replay", backpressure="wait")


def with_start(**start: object) -> tracking_pb2.TrackRequest:
    """``waiting_open()`` with ``OpenSession.start`` set to ``TrackStart(**start)``."""
    req = waiting_open()
    req.open.start.CopyFrom(tracking_pb2.TrackStart(**start))  # type: ignore[arg-type]
    return req


def frame_request(index: int, image: common_pb2.Image | None = None,
                  timestamp: float | None = None) -> tracking_pb2.TrackRequest:
    return tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
        image=wire.encode_image(GOOD) if image is None else image, index=index,
        timestamp=index / 15.0 if timestamp is None else timestamp))


def raw(h: int, w: int, rgb: bytes) -> common_pb2.Image:
    return common_pb2.Image(raw=common_pb2.RawImage(height=h, width=w, rgb=rgb))


def encoded(data: bytes) -> common_pb2.Image:
    return common_pb2.Image(encoded=data)


def imencode(ext: str, img: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, buf = cv2.imencode(ext, img, params or [])
    assert ok
    return bytes(buf.tobytes())


def png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header says ``width`` x ``height`` RGB, with one row of data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * (1 + 3 * min(width, 4096))))
            + chunk(b"IEND", b""))


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def frame_with_int64_index(index: int) -> bytes:
    """A TrackRequest whose frame index is written as an int64 varint (a client with
    a signed index: -1 arrives as 2**64 - 1)."""
    image = wire.encode_image(GOOD).SerializeToString()
    frame = b"\x0a" + varint(len(image)) + image + b"\x10" + varint(index % 2**64)
    return b"\x12" + varint(len(frame)) + frame


def serialize(r: Request) -> bytes:
    return r if isinstance(r, bytes) else r.SerializeToString()


@dataclass
class Result:
    responses: list[tracking_pb2.TrackResponse] = field(default_factory=list)
    code: grpc.StatusCode | None = None  # None: the stream ended normally
    details: str = ""

    def of(self, kind: str) -> list:
        return [getattr(r, kind) for r in self.responses if r.WhichOneof("response") == kind]


def raw_channel(stack: Stack) -> grpc.Channel:
    return grpc.insecure_channel(stack.gateway, options=[
        ("grpc.max_send_message_length", 2 * MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)])


def track(stack: Stack, requests: Iterator[Request] | list[Request],
          on_response: Callable[[tracking_pb2.TrackResponse], None] | None = None,
          timeout_s: float = 120.0) -> Result:
    """The stream's responses and how it ended; requests go as bytes."""
    out = Result()
    with raw_channel(stack) as ch:
        call = ch.stream_stream(METHOD, request_serializer=serialize,
                                response_deserializer=tracking_pb2.TrackResponse.FromString)
        try:
            for r in call(iter(requests), metadata=AUTH, timeout=timeout_s):
                out.responses.append(r)
                if on_response is not None:
                    on_response(r)
        except grpc.RpcError as e:
            out.code, out.details = e.code(), e.details() or ""
    return out


def answers(result: Result) -> list[tuple[str, int, str]]:
    """(``pose``, frame, status) and (``error``, frame, code: message) in order."""
    out = []
    for r in result.responses:
        kind = r.WhichOneof("response")
        if kind == "pose":
            out.append(("pose", r.pose.frame, r.pose.status))
        elif kind == "error":
            out.append(("error", r.error.frame, f"{r.error.code}: {r.error.message}"))
    return out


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
_JPEG = imencode(".jpg", GOOD)
_PNG = imencode(".png", GOOD)

# (what, the request's image or whole frame request at index i, words in the error)
BAD_FRAMES: list[tuple[str, Callable[[int], Request], str]] = [
    ("truncated JPEG", lambda i: frame_request(i, encoded(_JPEG[:len(_JPEG) // 2])),
     "decodable"),
    ("JPEG without its last bytes", lambda i: frame_request(i, encoded(_JPEG[:-2])),
     "decodable"),
    ("JPEG header only", lambda i: frame_request(i, encoded(_JPEG[:120])), "decodable"),
    ("truncated PNG", lambda i: frame_request(i, encoded(_PNG[:len(_PNG) // 2])),
     "decodable"),
    ("PNG signature only", lambda i: frame_request(i, encoded(_PNG[:8])), "decodable"),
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
FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 1e-300, 1e300, 0.5, 1e6,
          -1e6, 100.0, 127.0, 199.999, 200.0, 200.001]
SIZES = [0, 1, 7, 8, 199, 200, 201, 4096, 4097, 2**31, 2**32 - 1]


def random_image(rng: random.Random) -> common_pb2.Image | None:
    pick = rng.randrange(8)
    if pick == 0:
        return None
    if pick == 1:
        h, w = rng.choice(SIZES), rng.choice(SIZES)
        n = h * w * 3 if h * w <= 4096 * 4096 else 0
        size = rng.choice([n, n - 1, n + 1, 0, rng.randrange(1, 200_000)])
        return raw(h, w, bytes(max(size, 0)) if size < 1_000_000 else bytes(1000))
    data = rng.choice([_JPEG, _PNG])
    if pick == 2:  # truncated
        return encoded(data[:rng.randrange(len(data))])
    if pick == 3:  # bytes flipped: may still decode
        b = bytearray(data)
        for _ in range(rng.randrange(1, 20)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return encoded(bytes(b))
    if pick == 4:
        return encoded(rng.randbytes(rng.randrange(0, 3000)))
    if pick == 5:
        return encoded(png_claiming(rng.choice(SIZES), rng.choice(SIZES)))
    return wire.encode_image(GOOD, rng.choice(["raw", "png", "jpeg"]))


def random_frame(rng: random.Random, last: int) -> Request:
    """A TrackRequest of random field values, a malformed message, or a request that
    is not a frame."""
    pick = rng.randrange(20)
    if pick == 0:
        return rng.randbytes(rng.randrange(1, 64))
    if pick == 1:
        return tracking_pb2.TrackRequest()
    if pick == 2:
        return random_open(rng)
    index = rng.choice([last + 1, last + rng.randrange(1, 5), last, max(last - 1, 0), 0,
                        2**63, UINT64_MAX, rng.randrange(2**63, 2**64)])
    timestamp = rng.choice([*FLOATS, index / 15.0, index / 15.0])
    msg = tracking_pb2.Frame(index=index, timestamp=timestamp)
    image = random_image(rng)
    if image is not None:
        msg.image.CopyFrom(image)
    return tracking_pb2.TrackRequest(frame=msg)


def random_open(rng: random.Random) -> tracking_pb2.TrackRequest:
    """An OpenSession with one to three fields of the good one replaced at random."""
    req = waiting_open()
    o = req.open
    for _ in range(rng.randrange(1, 4)):
        name = rng.choice(["fx", "fy", "cx", "cy", "width", "height", "distortion", "fps",
                           "patient_id", "map_version", "method", "options"])
        if name in ("fx", "fy", "cx", "cy"):
            setattr(o.camera, name, rng.choice(FLOATS))
        elif name in ("width", "height"):
            setattr(o.camera, name, rng.choice(SIZES))
        elif name == "distortion":
            del o.camera.distortion[:]
            o.camera.distortion.extend(rng.choice(FLOATS) for _ in range(rng.choice([0, 1, 5, 6])))
        elif name == "fps":
            o.fps = rng.choice([*FLOATS, 15.0, 240.0, 240.1])
        elif name == "patient_id":
            o.patient_id = rng.choice(["", "nobody", "../x", "a" * 65, "é", PATIENT.upper()])
        elif name == "map_version":
            o.map_version = rng.choice([1, 2, 2**32 - 1])
        elif name == "method":
            o.method = rng.choice(["fam", "depth-reg", "semantic-only", "breath-vl-depth",
                                   "x", "BREATH-VL"])
        else:
            o.options.max_pending_frames = rng.choice([1, 256, 257, 2**32 - 1])
            o.options.max_evaluations = rng.choice([0, 1, 1000, 1001])
            o.options.optimizer = rng.choice(["", "powell", "batched", "x"])
    return req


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
