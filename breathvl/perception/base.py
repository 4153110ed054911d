"""The small interfaces of the perception stage and the values they return.

Frames are ``(H, W, 3) uint8`` RGB arrays as sent by the scope (distorted). Pixel
coordinates have their origin at the top-left pixel's corner, in the frame's own
pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl.geometry import einsum_sum3


def check_frame(frame: object, width: int | None = None, height: int | None = None
                ) -> NDArray[np.uint8]:
    """The frame as a (H, W, 3) uint8 array, or BadFrame naming what is wrong.

    When ``width``/``height`` are given the frame must have exactly that size.
    """
    if not isinstance(frame, np.ndarray):
        raise BadFrame(f"a frame must be a numpy array, got {type(frame).__name__}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise BadFrame(f"a frame must be (H, W, 3) RGB, got shape {frame.shape}")
    if frame.dtype != np.uint8:
        raise BadFrame(f"a frame must be uint8, got {frame.dtype}")
    h, w = frame.shape[:2]
    if (width is not None and w != width) or (height is not None and h != height):
        raise BadFrame(f"frame is {w}x{h} px but the camera is {width}x{height} px")
    return frame


class DepthResponse(NamedTuple):
    """What a depth estimator returns for a wall seen along a ray, up to scale:
    ``d^distance · cos(incidence)^incidence · cos(ray angle)^ray`` with ``d`` the
    distance along the ray (mm), the incidence angle between the ray and the wall's
    normal, and the ray's angle to the optical axis. z-depth is ``(1, 0, 1)``.
    Renderers that compare a mesh with an estimate (registration, the atlas) render
    this instead of plain depth."""

    distance: float
    incidence: float
    ray: float


Z_DEPTH_RESPONSE = DepthResponse(1.0, 0.0, 1.0)
"""z-depth (distance along the optical axis): what a depth network estimates."""

MIN_INCIDENCE_COS = 0.03
"""Floor of cos(incidence) in a response (walls seen at grazing angles)."""


def response_along_rays(response: DepthResponse, distance: NDArray[np.floating],
                        directions: NDArray[np.floating], faces: NDArray[np.integer],
                        face_normals: NDArray[np.floating], ray_cos: NDArray[np.floating]
                        ) -> NDArray[np.float64]:
    """The value of ``response`` for N rays that hit (or missed) a mesh.

    Args:
        distance: (N,) distance along each ray to the wall, mm (already capped).
        directions: (N, 3) unit ray directions, same frame as ``face_normals``.
        faces: (N,) index of the face hit, -1 where none (incidence term 1 there).
        face_normals: (F, 3) unit normals of the mesh's faces.
        ray_cos: (N,) cosine of each ray's angle to the optical axis.
    Returns:
        (N,) ``d^a · max(cos incidence, MIN_INCIDENCE_COS)^b · ray_cos^c``.
    """
    a, b, c = response
    q = np.asarray(distance, dtype=np.float64) ** a
    if b != 0.0:
        hit = faces >= 0
        cos = np.ones(len(q))
        n, d = face_normals[faces[hit]], directions[hit]
        # np.einsum("ij,ij->i", n, d) bit for bit, faster
        cos[hit] = np.abs(einsum_sum3(*(n[:, k] * d[:, k] for k in range(3))))
        q = q * np.maximum(cos, MIN_INCIDENCE_COS) ** b
    if c != 0.0:
        q = q * np.asarray(ray_cos, dtype=np.float64) ** c
    return q


class DepthEstimator(Protocol):
    """frame -> relative depth.

    Attributes:
        name: backend name.
        response: what the estimate is, geometrically (:class:`DepthResponse`).
        undistorts: True when the estimate is an undistorted pinhole view of the
            frame; False when it keeps the frame's own (distorted) pixels.
    """

    name: str
    response: DepthResponse
    undistorts: bool

    def estimate(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        """(H, W, 3) uint8 RGB -> (H, W) float32 relative z-depth: positive, larger is
        farther, unknown scale (only ratios mean something). Raises BadFrame."""
        ...


class NamedPoint(Protocol):
    """A named point in a frame's pixels (corner origin): a landmark, a branch's
    projected landmark, a proposed landmark."""

    @property
    def name(self) -> str: ...
    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...


@dataclass(frozen=True)
class LandmarkDetection:
    """An anatomical landmark found in a frame.

    Attributes:
        name: branch name whose lumen centre this is (SPEC.md names).
        x, y: pixel coordinates in the frame, corner origin.
        visibility: detector confidence that the landmark is visible, in [0, 1].
        source: ``model`` (a landmark detector) or ``lumen`` (a tracked lumen mapped
            onto the airway tree).
    """

    name: str
    x: float
    y: float
    visibility: float
    source: str = "model"


class LandmarkDetector(Protocol):
    """frame -> anatomical landmarks."""

    name: str

    def detect(self, frame: NDArray[np.uint8]) -> list[LandmarkDetection]:
        """Landmarks in the (H, W, 3) uint8 RGB frame, any visibility. Raises BadFrame."""
        ...
