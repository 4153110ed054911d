"""The camera on the wire (``CameraIntrinsics`` in common.proto): focal lengths and
principal point in px (origin at the top-left pixel's corner), the frames' size,
OpenCV distortion (k1 k2 p1 p2 k3).

:func:`camera_to_proto` takes anything with those attributes (the library's
``Intrinsics``, a :class:`Camera`); :func:`camera_from_proto` checks what comes
off the wire and gives a :class:`Camera`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from breathvl_wire.v1 import common_pb2 as pb

MAX_FRAME_PIXELS = 4096 * 4096
"""Largest frame (width x height, px) accepted off the wire."""
MIN_FRAME_SIDE = 8
"""Smallest camera width or height (px) accepted off the wire."""
FOCAL_RANGE = (0.05, 50.0)
"""Focal lengths accepted off the wire, as multiples of the image's larger side (px):
fields of view from about 1 to about 170 degrees; smaller values are intrinsics in
normalized units, not pixels."""
MAX_DISTORTION = 100.0
"""Largest absolute distortion coefficient accepted off the wire."""


class CameraLike(Protocol):
    """A pinhole camera: ``fx``, ``fy``, ``cx``, ``cy`` (px), ``width``, ``height``
    (px), ``distortion`` (5 OpenCV coefficients)."""

    @property
    def fx(self) -> float: ...

    @property
    def fy(self) -> float: ...

    @property
    def cx(self) -> float: ...

    @property
    def cy(self) -> float: ...

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def distortion(self) -> tuple[float, ...]: ...


@dataclass(frozen=True)
class Camera:
    """A pinhole camera as the wire carries it (see the module docstring)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


def camera_to_proto(k: CameraLike) -> pb.CameraIntrinsics:
    """The camera as a ``CameraIntrinsics``."""
    return pb.CameraIntrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width,
                               height=k.height, distortion=list(k.distortion))


def camera_from_proto(msg: pb.CameraIntrinsics) -> Camera:
    """The camera (no distortion when none is sent); raises ValueError naming the bad
    field: a non-finite value, an image size outside [MIN_FRAME_SIDE, MAX_FRAME_PIXELS],
    focal lengths outside FOCAL_RANGE, a principal point outside the image, or a
    distortion coefficient beyond MAX_DISTORTION."""
    dist = list(msg.distortion) or [0.0] * 5
    if len(dist) != 5:
        raise ValueError(f"camera distortion needs 5 coefficients (k1 k2 p1 p2 k3), "
                         f"got {len(dist)}")
    for name, v in (("fx", msg.fx), ("fy", msg.fy), ("cx", msg.cx), ("cy", msg.cy)):
        if not math.isfinite(v):
            raise ValueError(f"camera intrinsics must be finite numbers, got {name}={v}")
    if not all(math.isfinite(v) for v in dist):
        raise ValueError(f"camera intrinsics must be finite numbers, got distortion={dist}")
    w, h = int(msg.width), int(msg.height)
    if min(w, h) < MIN_FRAME_SIDE:
        raise ValueError(f"camera image size {w}x{h} is too small: width and height must "
                         f"be at least {MIN_FRAME_SIDE} px")
    if w * h > MAX_FRAME_PIXELS:
        raise ValueError(f"camera image size {w}x{h} is too large (at most "
                         f"{MAX_FRAME_PIXELS} pixels)")
    lo, hi = FOCAL_RANGE[0] * max(w, h), FOCAL_RANGE[1] * max(w, h)
    for name, f in (("fx", msg.fx), ("fy", msg.fy)):
        if not lo <= f <= hi:
            raise ValueError(f"camera {name}={f:g} px is outside [{lo:g}, {hi:g}] px for a "
                             f"{w}x{h} image (focal lengths in pixels, not normalized)")
    for name, c, size in (("cx", msg.cx, w), ("cy", msg.cy, h)):
        if not 0.0 <= c <= size:
            raise ValueError(f"camera {name}={c:g} px is outside the {w}x{h} image "
                             f"([0, {size}] px)")
    if any(abs(v) > MAX_DISTORTION for v in dist):
        raise ValueError(f"camera distortion coefficients must be within "
                         f"+-{MAX_DISTORTION:g}, got {dist}")
    d0, d1, d2, d3, d4 = (float(v) for v in dist)
    return Camera(fx=msg.fx, fy=msg.fy, cx=msg.cx, cy=msg.cy, width=w, height=h,
                  distortion=(d0, d1, d2, d3, d4))
