"""How much a frame's pose can be trusted: the tracking state, a confidence and a
radius the true position is likely within.

A navigation UI greys out a pose whose state is not ``tracking``. Methods that keep
a single hypothesis (the paper's ``breath-vl`` and its baselines) do not estimate
their own reliability: their frames carry no quality (``None``; ``null`` in
``frames.jsonl``, the fields absent on the wire), never a made-up one.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class TrackingState(StrEnum):
    """``tracking``: the belief is concentrated and the pose is supported;
    ``uncertain``: it is spread (several branches or places are plausible);
    ``lost``: no hypothesis explains the frames, the tracker relocalizes globally."""

    TRACKING = "tracking"
    UNCERTAIN = "uncertain"
    LOST = "lost"


@dataclass(frozen=True)
class TrackingQuality:
    """The reliability of one frame's pose.

    Attributes:
        state: see :class:`TrackingState`.
        confidence: in [0, 1]: the probability mass the tracker gives to the
            reported pose's neighbourhood (its branch and the hypotheses within a
            few millimetres).
        position_spread_mm: how far (mm) the true position can be from the
            reported one: for the navigator the radius that holds 90 % of its place
            belief (or the weighted RMS distance of its hypotheses, when larger).
    """

    state: TrackingState
    confidence: float
    position_spread_mm: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", TrackingState(self.state))
        object.__setattr__(self, "confidence", min(1.0, max(0.0, float(self.confidence))))
        object.__setattr__(self, "position_spread_mm", max(0.0, float(self.position_spread_mm)))

    def to_dict(self) -> dict[str, object]:
        """``{"tracking_state", "confidence", "position_spread_mm"}``, as in
        ``frames.jsonl`` and ``PoseUpdate``."""
        return {"tracking_state": self.state.value, "confidence": float(self.confidence),
                "position_spread_mm": float(self.position_spread_mm)}
