"""A session's camera, decided once when the session opens: the library's values
(the camera, its working resolution, a real scope's optics and field of view) and
the messages the gateway's stages send the internal services, built from them once
instead of on every call.

The working resolution is :class:`~breathvl.perception.working.WorkingCamera`'s
(the library's tracker reduces its frames the same way), so that the stack gives
the library's poses at any resolution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import Intrinsics
from breathvl.io.optics import ScopeOptics
from breathvl.perception.working import WorkingCamera
from breathvl_wire.v1 import common_pb2
from services.common import wire


def scope_optics_fields(camera: common_pb2.CameraIntrinsics,
                        optics: common_pb2.ScopeOptics | None) -> dict[str, Any]:
    """The ``optics``, ``optics_width`` and ``optics_height`` fields of a perception
    or vlm request for a real scope's optics of ``camera``'s (cropped) frames, which
    are sent cropped (the crop left out) and reduced to the working camera; none
    without optics."""
    if optics is None:
        return {}
    msg = common_pb2.ScopeOptics()
    msg.CopyFrom(optics)
    msg.ClearField("crop")
    return {"optics": msg, "optics_width": camera.width, "optics_height": camera.height}


@dataclass(frozen=True)
class SessionCamera:
    """The camera of one session's frames (after a real scope's crop).

    Attributes:
        working: the camera and its working resolution.
        optics: a real scope's optics (None: a plain camera).
        message: the camera as the registration service is sent it.
        working_message: the working camera, as the perception and vlm services are
            sent it with every (reduced) frame.
        optics_message: the optics on the wire (with the crop), None without.
        optics_fields: the optics fields of a perception or vlm request
            (:func:`scope_optics_fields`).
        fov: the field of view, (H, W) bool at the camera's size; None without
            optics.
    """

    working: WorkingCamera
    optics: ScopeOptics | None
    message: common_pb2.CameraIntrinsics
    working_message: common_pb2.CameraIntrinsics
    optics_message: common_pb2.ScopeOptics | None
    optics_fields: dict[str, Any]
    fov: NDArray[np.bool_] | None

    @classmethod
    def of(cls, camera: Intrinsics, optics: ScopeOptics | None = None) -> SessionCamera:
        working = WorkingCamera.of(camera)
        message = wire.intrinsics_to_proto(camera)
        working_message = message if working.factor == 1 else wire.intrinsics_to_proto(
            working.working)
        optics_message = None if optics is None else wire.optics_to_proto(
            optics, camera.width, camera.height)
        fov = None if optics is None else optics.fov_mask(camera.width, camera.height)
        return cls(working, optics, message, working_message, optics_message,
                   scope_optics_fields(message, optics_message), fov)

    @property
    def intrinsics(self) -> Intrinsics:
        return self.working.camera

    @property
    def factor(self) -> int:
        return self.working.factor

    @property
    def crop(self) -> tuple[int, int, int, int] | None:
        """The crop of the frames as sent (a real scope's), None without."""
        return None if self.optics is None else self.optics.crop

    def working_image(self, frame: NDArray[np.uint8]) -> common_pb2.Image:
        """A frame at the camera's size, or already at the working size (the gateway
        decodes a JPEG reduced), as the raw working-size image the perception and
        vlm services are sent."""
        return wire.encode_image(self.working.reduce(frame), "raw")
