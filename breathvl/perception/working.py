"""Perception at a working resolution: a scope's frame reduced by a power of two
before depth, lumens and landmarks are estimated, so that their cost does not grow
with the scope's resolution (400×400 up to 1920×1080).

The reduction is by halving (cv2.INTER_AREA, 2×2 means: the exact fast path of
OpenCV), as often as the frame stays above :data:`WORKING_PIXELS`; a frame of at
most that many pixels (the 200×200 bench cases) is used as it is, so results there
are unchanged. Pixel coordinates found at the working size (corner origin) are
multiplied by the factor to give frame pixels.

The library (:class:`WorkingPerception`, and
:class:`breathvl.semantic.working.WorkingBackend` for the slow loop) and the stack's
gateway (which sends the perception and vlm services the reduced frame with the
working camera) reduce the same way, so both give the same poses at any resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import Intrinsics
from breathvl.perception.base import LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.perception.stage import Percept, Perception

WORKING_PIXELS = 80_000
"""Most pixels of a frame perceived at its own size (twice a 200×200 frame)."""


def working_factor(width: int, height: int, max_pixels: int = WORKING_PIXELS) -> int:
    """The power of two by which a ``width`` x ``height`` frame is reduced: the
    smallest that brings it to at most ``max_pixels`` (1 = not reduced), never below
    16 px a side."""
    f = 1
    while (width // f) * (height // f) > max_pixels and min(width, height) // (2 * f) >= 16:
        f *= 2
    return f


def working_size(width: int, height: int) -> tuple[int, int]:
    """(width, height) of a ``width`` x ``height`` frame at its working resolution."""
    f = working_factor(width, height)
    return width // f, height // f


def working_intrinsics(k: Intrinsics, factor: int) -> Intrinsics:
    """The camera of the frame reduced by ``factor``: pixels scale (corner origin
    kept), the distortion coefficients (of normalized coordinates) are the same."""
    if factor == 1:
        return k
    s = 1.0 / factor
    return replace(k, fx=k.fx * s, fy=k.fy * s, cx=k.cx * s, cy=k.cy * s,
                   width=k.width // factor, height=k.height // factor)


def reduce_frame(frame: NDArray[np.uint8], factor: int) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 -> (H // factor, W // factor, 3), by halving ``log2(factor)``
    times (a row or column left over by an odd size is dropped first)."""
    out = frame
    f = factor
    while f > 1:
        h, w = out.shape[0] // 2, out.shape[1] // 2
        out = np.asarray(cv2.resize(np.ascontiguousarray(out[: 2 * h, : 2 * w]), (w, h),
                                    interpolation=cv2.INTER_AREA), dtype=np.uint8)
        f //= 2
    return out


@dataclass(frozen=True)
class WorkingCamera:
    """A scope's camera and its frames at the working resolution: the one place the
    working resolution is decided, for the library's tracker (:class:`WorkingPerception`,
    :func:`breathvl.tracking.run.build_tracker`) and the stack's gateway (the frames
    and the camera it sends the perception and vlm services).

    Attributes:
        camera: the camera of the frames as sent (after a real scope's crop).
        factor: the reduction, a power of two (:func:`working_factor`).
        working: the camera of the reduced frames (:func:`working_intrinsics`).
    """

    camera: Intrinsics
    factor: int
    working: Intrinsics

    @classmethod
    def of(cls, camera: Intrinsics) -> WorkingCamera:
        factor = working_factor(camera.width, camera.height)
        return cls(camera, factor, working_intrinsics(camera, factor))

    @property
    def full_shape(self) -> tuple[int, int]:
        """(H, W) of a frame at the camera's size."""
        return self.camera.height, self.camera.width

    def reduce(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """A frame at the camera's size reduced to the working size; a frame already
        at the working size (the gateway decodes a large JPEG reduced) as it is."""
        if self.factor == 1 or frame.shape[:2] != self.full_shape:
            return frame
        return reduce_frame(frame, self.factor)


def lumens_to_frame(lumens: tuple[Lumen, ...], factor: int) -> tuple[Lumen, ...]:
    """Lumens found at the working size, in frame pixels."""
    if factor == 1:
        return lumens
    return tuple(replace(m, x=m.x * factor, y=m.y * factor, area=m.area * factor * factor)
                 for m in lumens)


def landmarks_to_frame(found: tuple[LandmarkDetection, ...], factor: int
                       ) -> tuple[LandmarkDetection, ...]:
    """Landmark detections at the working size, in frame pixels."""
    if factor == 1:
        return found
    return tuple(replace(d, x=d.x * factor, y=d.y * factor) for d in found)


class WorkingPerception:
    """A perception stage at the working resolution of ``camera``: a frame at the
    camera's size is reduced (:func:`reduce_frame`) before ``inner`` (built for the
    working camera, :func:`working_intrinsics`) perceives it, a frame already at the
    working size is perceived as it is; lumens and landmarks come back in the camera's
    pixels, the depth map at the working size (registration resamples it to its
    grid). A camera of at most :data:`WORKING_PIXELS` is ``inner`` itself."""

    def __init__(self, inner: Perception, camera: Intrinsics) -> None:
        self.inner = inner
        self.working = WorkingCamera.of(camera)
        self.factor = self.working.factor

    def perceive(self, frame: NDArray[np.uint8]) -> Percept:
        f = self.factor
        if f == 1:
            return self.inner.perceive(frame)
        p = self.inner.perceive(self.working.reduce(frame))
        return replace(p, lumens=lumens_to_frame(p.lumens, f),
                       landmarks=landmarks_to_frame(p.landmarks, f))
