"""Wire messages the tests build, shared by the unit and integration tests."""

from __future__ import annotations

from breathvl.geometry import Intrinsics
from breathvl_wire.v1 import common_pb2
from services.common import wire


def camera_proto(k: Intrinsics | None = None, **fields: object) -> common_pb2.CameraIntrinsics:
    """``k`` (default the 200x200 bronchoscope, fx 127) as a CameraIntrinsics message,
    with ``fields`` replaced (``distortion`` a list)."""
    msg = wire.intrinsics_to_proto(k or Intrinsics.default_bronchoscope())
    for name, value in fields.items():
        if name == "distortion":
            del msg.distortion[:]
            msg.distortion.extend(value)  # type: ignore[call-overload]
        else:
            setattr(msg, name, value)
    return msg
