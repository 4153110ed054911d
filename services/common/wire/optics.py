"""A real scope's optics on the wire (``ScopeOptics`` in common.proto) as the
library's :class:`~breathvl.io.optics.ScopeOptics`, both ways; what comes off the
wire is checked and refused with a ValueError naming the field
(``optics.fov.circle: ...``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.geometry import Intrinsics
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting
from breathvl_wire import optics as wo
from breathvl_wire.camera import MAX_FRAME_PIXELS
from breathvl_wire.images import PNG_SIGNATURE
from breathvl_wire.optics import FOV_KINDS, MAX_POLYGON_POINTS, MAX_VIGNETTING_BINS
from breathvl_wire.v1 import common_pb2 as pb

__all__ = ["FOV_KINDS", "MAX_POLYGON_POINTS", "MAX_VIGNETTING_BINS", "InlineFovMask",
           "fov_from_proto", "fov_to_proto", "mask_to_png", "optics_camera",
           "optics_from_proto", "optics_to_proto", "vignetting_from_proto",
           "vignetting_to_proto"]


@dataclass(frozen=True)
class InlineFovMask(FieldOfView):
    """A ``mask`` field of view whose image travels with it (``png``: the bytes of
    a PNG, as ``FieldOfView.mask_png`` carries it) instead of lying in a file beside
    camera.json. :func:`breathvl.io.case.write_scope` writes it as a file."""

    png: bytes = b""

    def __post_init__(self) -> None:
        if self.kind != "mask" or not self.png:
            raise InvalidCase("an inline field-of-view mask needs kind mask and its PNG "
                              "bytes")

    def mask(self, width: int, height: int) -> NDArray[np.bool_]:
        """(height, width) bool, True where the image is non-zero; InvalidCase for
        an image that does not decode or is of another size."""
        return _png_mask(self.png, width, height)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "mask", "file": "fov.png"}


def _png_mask(png: bytes, width: int, height: int) -> NDArray[np.bool_]:
    img = None
    if png.startswith(PNG_SIGNATURE):
        try:
            img = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        except cv2.error:
            img = None
    if img is None:
        raise InvalidCase("the field-of-view mask is not a decodable PNG image")
    if img.shape != (height, width):
        raise InvalidCase(f"the field-of-view mask is {img.shape[1]}x{img.shape[0]} px, "
                          f"the frame {width}x{height}")
    return np.asarray(img > 0)


def _finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite numbers, got {list(values)}")


def mask_to_png(mask: NDArray[np.bool_]) -> bytes:
    """An (H, W) bool mask as the bytes of an 8-bit grey PNG (255 inside, 0 outside)."""
    ok, buf = cv2.imencode(".png", np.where(np.asarray(mask, dtype=bool), 255, 0)
                           .astype(np.uint8))
    if not ok:
        raise ValueError("cannot encode the field-of-view mask as PNG")
    return bytes(buf.tobytes())


def fov_to_proto(fov: FieldOfView, width: int, height: int) -> pb.FieldOfView:
    """A field of view of a ``width`` x ``height`` frame (the cropped frame): a
    ``mask`` goes as PNG bytes (its file read, InvalidCase when it is missing or of
    another size; an :class:`InlineFovMask` as its own bytes)."""
    if fov.kind == "mask":
        png = fov.png if isinstance(fov, InlineFovMask) else mask_to_png(fov.mask(width, height))
        return wo.fov_to_proto("mask", mask_png=png)
    return wo.fov_to_proto(fov.kind, circle=fov.circle, points=fov.points)


def fov_from_proto(msg: pb.FieldOfView, width: int, height: int) -> FieldOfView:
    """The field of view of a ``width`` x ``height`` frame (the cropped frame).
    Raises ValueError naming the field (``optics.fov...``): an unknown kind, a
    circle without a positive radius or wholly outside the frame, a polygon with
    fewer than 3 points (or more than MAX_POLYGON_POINTS) or wholly outside, a mask
    that is not a PNG of the frame's size or has no pixel inside, a non-finite
    number, or the fields of another kind set."""
    kind = msg.kind
    if kind not in FOV_KINDS:
        raise ValueError(f"optics.fov.kind must be one of {', '.join(FOV_KINDS)}, "
                         f"got {kind!r}")
    others = [f.name for f, _ in msg.ListFields()
              if f.name != "kind" and f.name != {"circle": "circle", "polygon": "points",
                                                 "mask": "mask_png"}.get(kind)]
    if others:
        raise ValueError(f"optics.fov: {', '.join(others)} set for a field of view of "
                         f"kind {kind!r}")
    if kind == "circle":
        if not msg.HasField("circle"):
            raise ValueError("optics.fov.circle: a circular field of view needs cx, cy and r")
        c = msg.circle
        _finite("optics.fov.circle", c.cx, c.cy, c.r)
        if c.r <= 0:
            raise ValueError(f"optics.fov.circle: the radius r must be > 0 px, got {c.r:g}")
        if c.cx + c.r <= 0 or c.cx - c.r >= width or c.cy + c.r <= 0 or c.cy - c.r >= height:
            raise ValueError(f"optics.fov.circle: the circle ({c.cx:g}, {c.cy:g}, r {c.r:g}) "
                             f"lies outside the {width}x{height} px frame")
        return FieldOfView("circle", circle=(float(c.cx), float(c.cy), float(c.r)))
    if kind == "polygon":
        n = len(msg.points)
        if not 3 <= n <= MAX_POLYGON_POINTS:
            raise ValueError(f"optics.fov.points: a polygonal field of view needs 3 to "
                             f"{MAX_POLYGON_POINTS} points, got {n}")
        pts = tuple((float(p.x), float(p.y)) for p in msg.points)
        _finite("optics.fov.points", *(v for pt in pts for v in pt))
        xs, ys = [x for x, _ in pts], [y for _, y in pts]
        if max(xs) <= 0 or min(xs) >= width or max(ys) <= 0 or min(ys) >= height:
            raise ValueError(f"optics.fov.points: the polygon lies outside the "
                             f"{width}x{height} px frame")
        return FieldOfView("polygon", points=pts)
    if kind == "mask":
        if not msg.mask_png:
            raise ValueError("optics.fov.mask_png: a mask field of view needs the mask's "
                             "PNG bytes")
        try:
            inside = _png_mask(msg.mask_png, width, height)
        except InvalidCase as e:
            raise ValueError(f"optics.fov.mask_png: {e}") from None
        if not inside.any():
            raise ValueError("optics.fov.mask_png: the mask has no pixel inside (non-zero)")
        return InlineFovMask("mask", png=bytes(msg.mask_png))
    return FieldOfView()


def vignetting_to_proto(v: Vignetting) -> pb.Vignetting:
    return wo.vignetting_to_proto(v.centre, v.radii, v.gain, v.frames)


def vignetting_from_proto(msg: pb.Vignetting) -> Vignetting:
    """The profile; ValueError naming the field (``optics.vignetting...``): no
    centre, fewer than 2 radii (or more than MAX_VIGNETTING_BINS), as many gains as
    radii, radii increasing, gains in (0, 1], finite numbers."""
    if not msg.HasField("centre"):
        raise ValueError("optics.vignetting.centre: the profile needs its centre (x, y) px")
    _finite("optics.vignetting.centre", msg.centre.x, msg.centre.y)
    radii, gain = list(msg.radii_px), list(msg.gain)
    if not 2 <= len(radii) <= MAX_VIGNETTING_BINS:
        raise ValueError(f"optics.vignetting.radii_px: 2 to {MAX_VIGNETTING_BINS} radii, "
                         f"got {len(radii)}")
    if len(gain) != len(radii):
        raise ValueError(f"optics.vignetting.gain: one gain per radius: {len(gain)} gains "
                         f"for {len(radii)} radii")
    _finite("optics.vignetting.radii_px", *radii)
    if any(b <= a for a, b in zip(radii, radii[1:], strict=False)):
        raise ValueError("optics.vignetting.radii_px: the radii must increase")
    if not all(0.0 < g <= 1.0 for g in gain):  # NaN fails too
        raise ValueError("optics.vignetting.gain: every gain must be in (0, 1]")
    return Vignetting(centre=(float(msg.centre.x), float(msg.centre.y)), radii=tuple(radii),
                      gain=tuple(gain), frames=int(msg.frames))


def optics_camera(k: Intrinsics, optics_width: int, optics_height: int
                  ) -> tuple[Intrinsics, int]:
    """(the camera of the frames a request's optics describe, the power of two by
    which they were reduced to ``k``'s): ``(k, 1)`` when ``optics_width`` and
    ``optics_height`` are 0 or ``k``'s size, else ``k`` scaled up by that factor
    (the inverse of :func:`~breathvl.perception.working.working_intrinsics`, exact:
    a power of two), of ``optics_width`` x ``optics_height``. Raises ValueError
    unless ``k`` is that size reduced by a power of two, or for a size over
    MAX_FRAME_PIXELS."""
    ow, oh = int(optics_width), int(optics_height)
    if (ow, oh) in ((0, 0), (k.width, k.height)):
        return k, 1
    if ow * oh > MAX_FRAME_PIXELS:
        raise ValueError(f"optics_width x optics_height {ow}x{oh} px is too large (at most "
                         f"{MAX_FRAME_PIXELS} pixels)")
    f = 2
    while f <= 64:
        if (ow // f, oh // f) == (k.width, k.height):
            return Intrinsics(fx=k.fx * f, fy=k.fy * f, cx=k.cx * f, cy=k.cy * f, width=ow,
                              height=oh, distortion=k.distortion), f
        f *= 2
    raise ValueError(f"optics_width x optics_height {ow}x{oh} px: the camera's "
                     f"{k.width}x{k.height} is not that size reduced by a power of two")


def optics_to_proto(optics: ScopeOptics, width: int, height: int) -> pb.ScopeOptics:
    """A scope's optics for a camera of ``width`` x ``height`` px (the cropped
    frame; a mask field of view is read and checked at that size, InvalidCase)."""
    return wo.optics_to_proto(
        crop=optics.crop,
        fov=None if optics.fov is None else fov_to_proto(optics.fov, width, height),
        vignetting=None if optics.vignetting is None else vignetting_to_proto(optics.vignetting),
        not_estimated=optics.not_estimated)


def optics_from_proto(msg: pb.ScopeOptics, width: int, height: int) -> ScopeOptics:
    """The optics of a camera of ``width`` x ``height`` px (the cropped frame).

    Raises ValueError naming the field (``optics.crop: ...``): a crop whose width or
    height is not the camera's, or whose far corner is beyond the largest frame
    (MAX_FRAME_PIXELS); a field of view :func:`fov_from_proto` refuses; a vignetting
    profile :func:`vignetting_from_proto` refuses.
    """
    crop = None
    if msg.HasField("crop"):
        c = msg.crop
        if (c.width, c.height) != (width, height):
            raise ValueError(f"optics.crop: the crop is {c.width}x{c.height} px but the "
                             f"camera {width}x{height}: the camera describes the cropped "
                             f"frame")
        if (c.x + c.width) * (c.y + c.height) > MAX_FRAME_PIXELS:
            raise ValueError(f"optics.crop: [{c.x}, {c.y}, {c.width}, {c.height}] lies "
                             f"outside the largest frame accepted ({MAX_FRAME_PIXELS} "
                             f"pixels)")
        crop = (int(c.x), int(c.y), int(c.width), int(c.height))
    fov = fov_from_proto(msg.fov, width, height) if msg.HasField("fov") else None
    vignetting = vignetting_from_proto(msg.vignetting) if msg.HasField("vignetting") else None
    return ScopeOptics(crop=crop, fov=fov, vignetting=vignetting,
                       not_estimated=dict(msg.not_estimated))
