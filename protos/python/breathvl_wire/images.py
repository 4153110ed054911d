"""Frames and depth maps on the wire (``Image``, ``Frame`` and ``DepthMap`` in
common.proto and tracking.proto), with numpy only.

An ``Image`` is ``encoded`` (JPEG or PNG bytes, decoded by whoever has a codec:
the services with OpenCV) or ``raw`` (RGB bytes, row-major). What comes off the
wire is checked before anything is decoded; a bad frame raises :class:`BadImage`
(a ValueError) saying why.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from breathvl_wire.camera import MAX_FRAME_PIXELS
from breathvl_wire.v1 import common_pb2 as pb
from breathvl_wire.v1 import tracking_pb2

MAX_FRAME_INDEX = 2**63 - 1
"""Largest frame index accepted off the wire (proposals carry it as an int64)."""
IMAGE_FORMATS = ("jpeg", "png", "raw")
"""Frame encodings on the wire (``jpg`` is accepted for ``jpeg``)."""

NOT_DECODABLE = "frame is not a decodable JPEG or PNG image"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...);
# 0xC4 (Huffman tables), 0xC8 (reserved) and 0xCC (arithmetic coding) are not frames
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class BadImage(ValueError):
    """A frame that cannot be used (no data, wrong size, not a JPEG or PNG)."""


def raw_image(frame: NDArray[np.uint8]) -> pb.Image:
    """An (H, W, 3) uint8 RGB frame as a ``raw`` Image (the RGB bytes, row-major);
    ValueError for another shape."""
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be (H, W, 3) RGB, got shape {frame.shape}")
    return pb.Image(raw=pb.RawImage(height=frame.shape[0], width=frame.shape[1],
                                    rgb=frame.tobytes()))


def encoded_size(data: bytes) -> tuple[int, int]:
    """(width, height) px that a JPEG or PNG says it has, read from its header without
    decoding it; raises BadImage for anything else."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise BadImage(f"{NOT_DECODABLE} (PNG without its IHDR header)")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if not data.startswith(JPEG_SIGNATURE):
        raise BadImage(f"{NOT_DECODABLE} (neither a JPEG nor a PNG signature)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                break
            return (int.from_bytes(data[i + 7:i + 9], "big"),
                    int.from_bytes(data[i + 5:i + 7], "big"))
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header
            break
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    raise BadImage(f"{NOT_DECODABLE} (JPEG without a frame header)")


def check_size(w: int, h: int, width: int | None, height: int | None, what: str) -> None:
    """BadImage for a size outside (0, MAX_FRAME_PIXELS], or other than ``width`` x
    ``height`` when they are given."""
    if w <= 0 or h <= 0 or w * h > MAX_FRAME_PIXELS:
        raise BadImage(f"{what} has an invalid size {w}x{h} (at most {MAX_FRAME_PIXELS} "
                       "pixels)")
    if (width is not None and w != width) or (height is not None and h != height):
        raise BadImage(f"frame is {w}x{h} px but the camera is {width}x{height} px")


def image_size(msg: pb.Image) -> tuple[int, int]:
    """(width, height) px of an Image, from a JPEG's or PNG's header or the raw
    fields; BadImage for an Image without data or an empty or undecodable one."""
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        if not msg.encoded:
            raise BadImage("empty encoded frame")
        return encoded_size(msg.encoded)
    if kind == "raw":
        return int(msg.raw.width), int(msg.raw.height)
    raise BadImage("frame has no image data (set encoded or raw)")


def raw_pixels(msg: pb.RawImage, width: int | None = None,
               height: int | None = None) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 RGB frame of a RawImage (a read-only view of its bytes);
    BadImage for a size :func:`check_size` refuses or the wrong number of bytes."""
    h, w = int(msg.height), int(msg.width)
    check_size(w, h, width, height, "raw frame")
    if len(msg.rgb) != h * w * 3:
        raise BadImage(f"raw frame of {w}x{h} needs {h * w * 3} RGB bytes, "
                       f"got {len(msg.rgb)}")
    return np.frombuffer(msg.rgb, dtype=np.uint8).reshape(h, w, 3)


def frame_index_and_time(msg: tracking_pb2.Frame) -> tuple[int, float]:
    """(index, timestamp s) of a ``Frame``; BadImage for an index beyond
    MAX_FRAME_INDEX or a timestamp that is not a finite number."""
    index = int(msg.index)
    if index > MAX_FRAME_INDEX:
        raise BadImage(f"frame index {index} is too large (at most {MAX_FRAME_INDEX})")
    if not math.isfinite(msg.timestamp):
        raise BadImage(f"frame timestamp must be a finite number of seconds, got "
                       f"{msg.timestamp}")
    return index, float(msg.timestamp)


def depth_to_proto(depth: NDArray[np.floating]) -> pb.DepthMap:
    """An (H, W) depth map (mm) as little-endian float32 bytes, row-major."""
    d = np.ascontiguousarray(depth, dtype="<f4")
    return pb.DepthMap(height=d.shape[0], width=d.shape[1], float32=d.tobytes())


def depth_from_proto(msg: pb.DepthMap) -> NDArray[np.float32]:
    """The (H, W) float32 depth map (mm); raises ValueError for a size that does not
    match the bytes."""
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0 or len(msg.float32) != h * w * 4:
        raise ValueError(f"depth map of {w}x{h} needs {h * w * 4} bytes, got {len(msg.float32)}")
    return np.frombuffer(msg.float32, dtype="<f4").reshape(h, w).astype(np.float32)
