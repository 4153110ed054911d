"""The scope's orientation carried by the frames' motion while the track is not trusted.

The frame motion (:mod:`breathvl.perception.frame_motion`) measures the camera's
rotation between consecutive frames, roll included, to a fraction of a degree per
pair (docs/frame-motion.md: roll drift over 30 pairs median 3.5°). That does not
depend on where the scope is in the map. So when the track turns ``uncertain`` or
``lost``, the orientation of the last ``tracking`` frame, turned by every frame's
measured rotation since, still says which way the scope looks in CT coordinates,
even while its position is unknown.

:class:`OrientationAnchor` keeps that orientation (the *anchor*): it is set to the
reported rotation on every ``tracking`` frame, and carried by the frame motion on
the others. While it is carried, a candidate pose pays
``weight / (1 + age / fade_frames) · angle²`` (rad) for turning away from it, age
being the frames since the last ``tracking`` one (the measured rotations drift, so
the older the anchor, the less it weighs); the navigator also re-injects places at
the anchor's roll. A relocalized pose then keeps the scope's roll and heading
instead of the cheapest of eight rolls, which in a round tube is a roll chosen by
chance (the flipped tracks of issue 26).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCheckpoint

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AnchorSettings:
    """Parameters of the orientation anchor (see the module docstring).

    Attributes:
        weight: cost per rad² of rotation away from the anchor one frame after the
            last ``tracking`` frame (0: off, the navigator as before). Chosen on the
            tuning set (``bench/sweep.py``): 0.02 tracked 5.64 mm against 6.83 off
            (0.01: 5.87, 0.05: 6.04, 0.15: 9.17); the held-out set confirmed it
            (6.58 against 6.98 mm, rotation 25.9° against 29.2°) but not for its
            heavy degradations (8.63 against 7.32 mm; docs/navigator.md).
        fade_frames: the weight halves after this many frames without a
            ``tracking`` frame (tuning set: 10 gave 5.83 mm, 90 gave 6.46).
        unmeasured_age: how many frames one frame without a measured rotation ages
            the anchor by (the scope may have turned unseen; tuning set: 5 gave
            6.41 mm against 5.65 on its 16 cases).
    """

    weight: float = 0.02
    fade_frames: float = 30.0
    unmeasured_age: float = 1.0

    def __post_init__(self) -> None:
        if self.weight < 0 or self.fade_frames <= 0 or self.unmeasured_age <= 0:
            raise ValueError("the orientation anchor needs weight >= 0, fade_frames > 0 "
                             f"and unmeasured_age > 0, not {self}")


class OrientationAnchor:
    """The anchored orientation of one session (none until its first ``tracking``
    frame)."""

    def __init__(self, settings: AnchorSettings | None = None) -> None:
        self.settings = settings or AnchorSettings()
        self.rotation: FloatArray | None = None
        self.age = 0.0

    @property
    def on(self) -> bool:
        """Whether the anchor is switched on."""
        return self.settings.weight > 0

    def ahead(self, motion_rotation: FloatArray | None) -> FloatArray | None:
        """The anchor carried to this frame by its measured rotation (``R_prev^T
        R_now``, None: not measured, the anchor stays); None when there is no anchor
        or the last frame was ``tracking`` (the navigator's own rotation prior
        covers that)."""
        if not self.on or self.rotation is None or self.age == 0:
            return None
        return self.rotation if motion_rotation is None else self.rotation @ motion_rotation

    def weight(self) -> float:
        """Cost per rad² of turning away from :meth:`ahead` this frame."""
        s = self.settings
        return s.weight / (1.0 + self.age / s.fade_frames)

    def advance(self, tracking: bool, reported_rotation: FloatArray,
                motion_rotation: FloatArray | None) -> None:
        """End of a frame: a ``tracking`` frame anchors at the reported rotation (3, 3);
        any other carries the anchor by the frame's measured rotation."""
        if not self.on:
            return
        if tracking:
            self.rotation = np.array(reported_rotation, dtype=np.float64)
            self.age = 0.0
        elif self.rotation is not None:
            if motion_rotation is None:
                self.age += self.settings.unmeasured_age
            else:
                self.rotation = self.rotation @ motion_rotation
                self.age += 1.0

    def state(self) -> dict[str, Any] | None:
        """JSON-ready state (None: no anchor)."""
        if self.rotation is None:
            return None
        return {"rotation": self.rotation.tolist(), "age": self.age}

    def restore(self, state: dict[str, Any] | None) -> None:
        """Take back what :meth:`state` returned; raises InvalidCheckpoint when it is
        malformed."""
        if state is None:
            self.rotation, self.age = None, 0.0
            return
        try:
            rotation = np.asarray(state["rotation"], dtype=np.float64).reshape(3, 3)
            age = float(state["age"])
        except (KeyError, TypeError, ValueError) as e:
            raise InvalidCheckpoint(f"malformed orientation anchor: {e!r}") from None
        if not np.all(np.isfinite(rotation)) or not np.isfinite(age) or age < 0:
            raise InvalidCheckpoint("the orientation anchor is not a rotation and an age")
        self.rotation, self.age = rotation, age
