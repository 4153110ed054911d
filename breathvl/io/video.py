"""Reading video files frame by frame (OpenCV), as RGB.

Frames everywhere in the library are ``(H, W, 3) uint8`` RGB arrays.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase


def read_frames(path: str | Path) -> Iterator[NDArray[np.uint8]]:
    """Yield every frame of the video at ``path`` as (H, W, 3) uint8 RGB, in order.

    Raises InvalidCase when the file is missing or OpenCV cannot open it.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidCase(f"video {p} does not exist")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise InvalidCase(f"video {p} cannot be decoded (not a video OpenCV reads)")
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


def video_fps(path: str | Path) -> float:
    """The frame rate the container declares, frames/s; 0 when it declares none or
    OpenCV cannot open it."""
    cap = cv2.VideoCapture(str(path))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS)) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return fps if np.isfinite(fps) and fps > 0 else 0.0


def write_video(path: str | Path, frames: Iterable[NDArray[np.uint8]], fps: float,
                width: int, height: int) -> int:
    """Write (H, W, 3) uint8 RGB frames of ``width`` x ``height`` px to an mp4 (mp4v,
    as the simulator writes cases) at ``fps``; returns the frames written.

    Raises InvalidCase for a frame of another size.
    """
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), float(fps),
                             (int(width), int(height)))
    n = 0
    try:
        for frame in frames:
            if frame.shape[:2] != (height, width):
                raise InvalidCase(f"frame {n} is {frame.shape[1]}x{frame.shape[0]} px, "
                                  f"the video {width}x{height}")
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        writer.release()
    return n
