"""Does a depth map hold on a real frame that has no ground truth? Its agreement with
the shading depth and with the frame's darkness (bench/real_depth.py, the real-scope
test of the shipped depth model)."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.stats import spearmanr

AGREEMENT_STRIDE = 4
"""Pixels between the samples of the correlations, each way."""


def darkness(frame: NDArray[np.uint8]) -> NDArray[np.float32]:
    """(H, W) darkness in [0, 1] of an (H, W, 3) uint8 RGB frame: 1 - its red channel
    (mucosa is red, so red follows the light's fall-off), blurred with σ = 2 px."""
    red = cv2.GaussianBlur(frame[..., 0].astype(np.float32), (0, 0), 2.0)
    return np.asarray(1.0 - red / 255.0, np.float32)


def depth_agreement(depth: NDArray[np.floating], shading: NDArray[np.floating],
                    frame: NDArray[np.uint8], stride: int = AGREEMENT_STRIDE
                    ) -> tuple[float, float]:
    """(ρ_shading, ρ_darkness): Spearman rank correlations over the frame's pixels
    (every ``stride``-th each way) of the log of ``depth`` with the log of the
    ``shading`` depth, and with :func:`darkness` (a scope's light falls off with
    distance, so a dark opening is far). Both maps are (H, W) of the frame's size, in
    any unit (ranks); both are positive where a depth map says what a bronchoscopist
    sees. NaN for a constant map."""
    if depth.shape != frame.shape[:2] or shading.shape != frame.shape[:2]:
        raise ValueError(f"depth {depth.shape} and shading {shading.shape} must be the "
                         f"frame's {frame.shape[:2]}")
    a = np.log(np.maximum(np.asarray(depth, np.float64), 1e-6))[::stride, ::stride].ravel()
    b = np.log(np.maximum(np.asarray(shading, np.float64), 1e-6))[::stride, ::stride].ravel()
    d = darkness(frame)[::stride, ::stride].ravel()
    if np.ptp(a) == 0:
        return float("nan"), float("nan")
    rs = float(spearmanr(a, b)[0]) if np.ptp(b) > 0 else float("nan")
    rd = float(spearmanr(a, d)[0]) if np.ptp(d) > 0 else float("nan")
    return rs, rd
