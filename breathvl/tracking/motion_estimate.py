"""What the navigator needs of the camera's motion between two frames (part 6):
:class:`breathvl.perception.frame_motion.FrameMotion` is one."""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class MotionEstimate(Protocol):
    """The camera's motion between two consecutive frames, read from the images
    (:class:`breathvl.perception.frame_motion.FrameMotion`)."""

    @property
    def rotation(self) -> FloatArray:
        """(3, 3) rotation of the camera at this frame relative to the previous one,
        in the previous camera's axes (``R_prev^T R_now``)."""
        ...

    @property
    def quality(self) -> float:
        """How far to trust it, in [0, 1]."""
        ...

    @property
    def translation_mm(self) -> FloatArray | None:
        """(3,) the camera's centre in the previous camera's axes, mm (None:
        unknown)."""
        ...
