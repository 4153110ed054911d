"""The viewer's virtual view: the airway map seen from the estimated pose, a shaded
depth image (the library's Embree :class:`~breathvl.registration.depth_render.DepthRenderer`
with a light at the camera: ``cos(incidence) / d^2``), as a JPEG.

It is rendered in the viewer's own path (the REST process's threads, throttled per
watched session), never in the tracking path.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.perception.base import DepthResponse
from breathvl.registration.depth_render import DepthRenderer

RENDER_WIDTH = 240
MAX_DEPTH_MM = 150.0
# a point light at the camera centre: irradiance cos(incidence) / d^2
LIGHT_AT_CAMERA = DepthResponse(distance=-2.0, incidence=1.0, ray=0.0)
# what the tone curve maps to white: a wall this far away, seen head-on
WHITE_AT_MM = 8.0
GAMMA = 2.2


class VirtualView:
    """Shaded views of ``amap`` through the camera ``intrinsics`` (undistorted, at
    ``width`` px, the frames' aspect)."""

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics,
                 width: int = RENDER_WIDTH) -> None:
        self.renderer = DepthRenderer(amap, intrinsics, width=width, max_depth=MAX_DEPTH_MM,
                                      response=LIGHT_AT_CAMERA)

    def image(self, rotation: NDArray[np.float64], position: NDArray[np.float64]
              ) -> NDArray[np.uint8]:
        """(h, w, 3) uint8 RGB, mucosa-tinted, at the camera-to-map ``rotation``
        (3, 3) and ``position`` (3,) mm. Walls nearer than WHITE_AT_MM saturate; a
        lumen whose end is open or far away is dark."""
        irradiance = self.renderer.render(np.asarray(rotation, dtype=np.float64)[None],
                                          np.asarray(position, dtype=np.float64)[None])[0]
        v = np.clip(irradiance.astype(np.float64) * WHITE_AT_MM ** 2, 0.0, 1.0) ** (1.0 / GAMMA)
        tint = np.array([1.0, 0.62, 0.55])  # pink-red mucosa
        return (v[..., None] * tint * 255.0 + 0.5).astype(np.uint8)

    def jpeg(self, rotation: NDArray[np.float64], position: NDArray[np.float64],
             quality: int = 80) -> bytes:
        """:meth:`image` as JPEG bytes."""
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(self.image(rotation, position),
                                                    cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ValueError("cannot encode the virtual view as JPEG")
        return buf.tobytes()
