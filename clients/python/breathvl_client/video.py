"""The video's frames, read with OpenCV as (H, W, 3) uint8 RGB, and a frame's
encoding on the wire (``jpeg``, ``png`` or ``raw``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl_client.errors import UsageError
from breathvl_wire.images import IMAGE_FORMATS, raw_image
from breathvl_wire.v1 import common_pb2 as pb

_EXTENSIONS = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}


def read_frames(path: str | Path) -> Iterator[NDArray[np.uint8]]:
    """Every frame of the video at ``path`` as (H, W, 3) uint8 RGB, in order;
    UsageError when the file is missing or OpenCV cannot open it."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"video {p} does not exist")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise UsageError(f"video {p} cannot be decoded (not a video OpenCV reads)")
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    finally:
        cap.release()


def count_frames(path: str | Path) -> int:
    """Number of frames the container declares (may be approximate for some codecs)."""
    cap = cv2.VideoCapture(str(path))
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()


def encode_image(frame: NDArray[np.uint8], fmt: str = "raw", quality: int = 95) -> pb.Image:
    """An (H, W, 3) uint8 RGB frame as an Image: ``raw`` (the RGB bytes, row-major),
    ``png`` (lossless) or ``jpeg`` (lossy, ``quality`` 0-100); ValueError for a
    frame that is not (H, W, 3) or an unknown format."""
    if fmt == "raw":
        return raw_image(frame)
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be (H, W, 3) RGB, got shape {frame.shape}")
    ext = _EXTENSIONS.get(fmt)
    if ext is None:
        raise ValueError(f"unknown image format {fmt!r}: {', '.join(IMAGE_FORMATS)}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"cannot encode the frame as {fmt}")
    return pb.Image(encoded=buf.tobytes())
