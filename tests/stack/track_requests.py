"""The ``Track`` stream as bytes on a raw gRPC channel, for fuzzing it against a real
stack (tests/integration/test_track_fuzz.py): requests built field by field (messages
that do not parse too; ``stream_stream`` with an identity serializer), the stream's
answers and how it ended, and seeded random frames and session opens.

The camera is the default bronchoscope (200x200); good frames are seeded noise
(``GOOD``); the patient is ``PATIENT`` (the fuzz's stack stores the Y airway there).
"""

from __future__ import annotations

import math
import random
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import cv2
import grpc
import numpy as np

from breathvl.geometry import Intrinsics
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common import wire
from services.common.grpc_server import MAX_MESSAGE_BYTES
from tests.protos import camera_proto
from tests.stack.services import TOKEN, Stack

PATIENT = "fuzz-y"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
K = Intrinsics.default_bronchoscope()  # 200x200
METHOD = "/breathvl.v1.Tracker/Track"
RNG = np.random.default_rng(18)
GOOD = RNG.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
INT64_MAX = 2**63 - 1
UINT64_MAX = 2**64 - 1

Request = tracking_pb2.TrackRequest | bytes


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


JPEG = imencode(".jpg", GOOD)
PNG = imencode(".png", GOOD)


# -- seeded random requests -------------------------------------------------------------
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
    data = rng.choice([JPEG, PNG])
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
