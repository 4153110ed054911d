"""A real scope's optics on the wire (``ScopeOptics`` in common.proto), built from
plain values: the crop (x, y, width, height px of the frame as recorded), the field
of view of the cropped frame (``full``, ``circle``, ``polygon``, or ``mask`` as the
bytes of a PNG), the vignetting profile and what a calibration could not estimate.

The checks of what comes off the wire give the library's values and are the
services' (``services.common.wire``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from breathvl_wire.v1 import common_pb2 as pb

FOV_KINDS = ("full", "circle", "polygon", "mask")
"""The field-of-view kinds (as camera.json's ``fov.kind``)."""
MAX_VIGNETTING_BINS = 4096
"""Most radii of a vignetting profile accepted off the wire."""
MAX_POLYGON_POINTS = 4096
"""Most vertices of a polygonal field of view accepted off the wire."""


def fov_to_proto(kind: str, circle: Sequence[float] | None = None,
                 points: Sequence[Sequence[float]] = (), mask_png: bytes = b""
                 ) -> pb.FieldOfView:
    """A field of view: ``circle`` (cx, cy, r px), ``polygon`` (``points`` (x, y)
    px), ``mask`` (``mask_png``: an 8-bit grey PNG of the cropped frame's size,
    non-zero inside) or ``full``."""
    if kind == "circle":
        assert circle is not None
        cx, cy, r = circle
        return pb.FieldOfView(kind="circle", circle=pb.FovCircle(cx=cx, cy=cy, r=r))
    if kind == "polygon":
        return pb.FieldOfView(kind="polygon", points=[pb.Vec2(x=x, y=y) for x, y in points])
    if kind == "mask":
        return pb.FieldOfView(kind="mask", mask_png=mask_png)
    return pb.FieldOfView(kind="full")


def vignetting_to_proto(centre: Sequence[float], radii: Sequence[float],
                        gain: Sequence[float], frames: int) -> pb.Vignetting:
    """A vignetting profile: relative brightness ``gain`` at each of ``radii`` (px,
    increasing) from ``centre`` (x, y px), estimated from ``frames`` frames."""
    return pb.Vignetting(centre=pb.Vec2(x=centre[0], y=centre[1]), radii_px=list(radii),
                         gain=list(gain), frames=int(frames))


def optics_to_proto(crop: Sequence[int] | None = None, fov: pb.FieldOfView | None = None,
                    vignetting: pb.Vignetting | None = None,
                    not_estimated: Mapping[str, str] | None = None) -> pb.ScopeOptics:
    """A scope's optics; a part that is None is not sent."""
    msg = pb.ScopeOptics(not_estimated=dict(not_estimated or {}))
    if crop is not None:
        x, y, w, h = crop
        msg.crop.CopyFrom(pb.PixelRect(x=x, y=y, width=w, height=h))
    if fov is not None:
        msg.fov.CopyFrom(fov)
    if vignetting is not None:
        msg.vignetting.CopyFrom(vignetting)
    return msg
