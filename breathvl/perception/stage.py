"""The perception stage of the tracker: everything it needs from one frame.

:class:`Perception` is the interface the tracker calls once per frame; it is
implemented in process by :class:`LocalPerception` (the library's estimators) and
over the network by the gateway's perception client. Lumens come back *untracked*
(:meth:`breathvl.perception.lumens.LumenDetector.detect_regions`): tracking them
over frames is session state, which stays with the tracker.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from breathvl.perception.base import (
    Z_DEPTH_RESPONSE,
    DepthEstimator,
    DepthResponse,
    LandmarkDetection,
    LandmarkDetector,
)
from breathvl.perception.lumens import Lumen, LumenDetector


@dataclass(frozen=True)
class Percept:
    """What perception found in one frame.

    Attributes:
        depth: (H, W) float32 relative depth (up to scale) at the frame's size, or at
            its working size (:mod:`breathvl.perception.working`: what the stack's
            perception service is sent); registration resamples it to its grid.
        response: what ``depth`` measures along a ray (for the registration renderer).
        lumens: untracked lumens, parents before children (``track_id`` = index,
            ``parent_id`` = the parent's index).
        landmarks: the anatomical landmark model's detections (frame pixels), empty
            without a model.
    """

    depth: NDArray[np.float32]
    response: DepthResponse
    lumens: tuple[Lumen, ...]
    landmarks: tuple[LandmarkDetection, ...] = ()


class Perception(Protocol):
    def perceive(self, frame: NDArray[np.uint8]) -> Percept:
        """Perceive one (H, W, 3) uint8 RGB frame; raises BadFrame for an unusable one."""
        ...


class LocalPerception:
    """Perception in this process: a depth estimator, the lumen detector and an
    optional landmark model."""

    def __init__(self, depth_estimator: DepthEstimator,
                 landmark_detector: LandmarkDetector | None = None,
                 lumen_detector: LumenDetector | None = None) -> None:
        self.depth_estimator = depth_estimator
        self.landmark_detector = landmark_detector
        self.lumen_detector = lumen_detector or LumenDetector()

    @property
    def response(self) -> DepthResponse:
        return getattr(self.depth_estimator, "response", Z_DEPTH_RESPONSE)

    @property
    def name(self) -> str:
        return str(getattr(self.depth_estimator, "name", type(self.depth_estimator).__name__))

    def perceive(self, frame: NDArray[np.uint8]) -> Percept:
        depth = np.asarray(self.depth_estimator.estimate(frame), dtype=np.float32)
        lumens = tuple(self.lumen_detector.detect_regions(frame))
        found: tuple[LandmarkDetection, ...] = ()
        if self.landmark_detector is not None:
            found = tuple(self.landmark_detector.detect(frame))
        return Percept(depth=depth, response=self.response, lumens=lumens, landmarks=found)


class FovPerception:
    """A perception stage restricted to the scope's field of view: ``inner``'s landmark
    detections outside ``fov`` ((H, W) bool at the camera's size, frame pixels) are
    dropped (the model sees black corners it was not trained for). The lumens are the
    lumen detector's, which applies the field of view itself
    (:meth:`LumenDetector.for_scope`); the depth map is left whole, and registration
    compares only the grid cells inside the field of view
    (:class:`~breathvl.registration.fam.FamCost`).

    ``scale``: ``inner`` answers in pixels of frames reduced by this factor from the
    camera's (a perception service sent the working-resolution frame,
    :mod:`breathvl.perception.working`): a detection at (x, y) is tested at
    (x * scale, y * scale), as :class:`~breathvl.perception.working.WorkingPerception`
    would give it in frame pixels, and kept in ``inner``'s pixels."""

    def __init__(self, inner: Perception, fov: NDArray[np.bool_], scale: int = 1) -> None:
        self.inner = inner
        self.fov = fov
        self.scale = int(scale)

    def perceive(self, frame: NDArray[np.uint8]) -> Percept:
        p = self.inner.perceive(frame)
        h, w = self.fov.shape
        f = self.scale

        def inside(x: float, y: float) -> bool:
            if f != 1:
                x, y = x * f, y * f
            i, j = int(y), int(x)
            return 0 <= i < h and 0 <= j < w and bool(self.fov[i, j])

        kept = tuple(d for d in p.landmarks if inside(d.x, d.y))
        return p if len(kept) == len(p.landmarks) else replace(p, landmarks=kept)
