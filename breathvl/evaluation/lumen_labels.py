"""Lumens found against lumen centres placed by hand on real frames (bench/real_lumens.py,
the real-scope test of the lumen detector): the issue's metric, F1 at 0.1 × min(H, W)
with one-to-one matching and the lumens that have no child lumen as the detections."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from breathvl.metrics.landmark_metrics import LandmarkCounts, match_landmarks
from breathvl.perception.lumens import Lumen, LumenDetector
from breathvl.perception.perceive import leaf_lumens

TOLERANCE_FRACTION = 0.1
"""A found lumen matches a labelled one within this fraction of the frame's shorter side."""


def label_counts(frame: NDArray[np.uint8], points: Sequence[Sequence[float]],
                 detector: LumenDetector,
                 tolerance_fraction: float = TOLERANCE_FRACTION
                 ) -> tuple[LandmarkCounts, list[Lumen]]:
    """TP/FP/FN of ``detector``'s openings (the lumens without a child, untracked) on
    the (H, W, 3) uint8 RGB ``frame`` against the hand-placed lumen centres
    ``points`` ((x, y), frame px, corner origin), and those openings."""
    h, w = frame.shape[:2]
    openings = leaf_lumens(detector.detect_regions(frame))
    counts = match_landmarks([("lumen", float(x), float(y)) for x, y in points],
                             [("lumen", lu.x, lu.y) for lu in openings],
                             tolerance_fraction * min(h, w))
    return counts, openings
