"""Reading video files frame by frame (OpenCV), as RGB.

Frames everywhere in the library are ``(H, W, 3) uint8`` RGB arrays.
"""

from __future__ import annotations

from collections.abc import Iterator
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
