"""Landmark detection F1@beta of SPEC.md.

Per frame, predicted and ground-truth landmarks are matched one-to-one, only between
landmarks of the same name. Within a name the matching is the assignment that first
maximizes the number of hits (pairs at pixel distance <= beta * min(H, W)) and then,
among those, minimizes the summed distance (Hungarian algorithm,
``scipy.optimize.linear_sum_assignment``, with pairs beyond the threshold priced out).
Matched hits are true positives, unmatched predictions false positives, unmatched
ground truth false negatives. Counts are summed over all evaluated frames and F1 is
computed once from the sums (micro F1). F1 is defined as 1.0 when there are no
ground-truth and no predicted landmarks at all (nothing to find, nothing invented).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

Landmark = tuple[str, float, float]
"""(branch name, x, y): pixel coordinates with the origin at the top-left corner."""

BETAS = (0.1, 1.0)


@dataclass(frozen=True)
class LandmarkCounts:
    """True positives, false positives and false negatives (landmark counts)."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    def __add__(self, other: LandmarkCounts) -> LandmarkCounts:
        return LandmarkCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)

    @property
    def f1(self) -> float:
        """2TP / (2TP + FP + FN); 1.0 when all counts are zero."""
        denom = 2 * self.tp + self.fp + self.fn
        return 1.0 if denom == 0 else 2 * self.tp / denom

    @property
    def precision(self) -> float:
        """TP / (TP + FP); 1.0 when nothing was predicted."""
        return 1.0 if self.tp + self.fp == 0 else self.tp / (self.tp + self.fp)

    @property
    def recall(self) -> float:
        """TP / (TP + FN); 1.0 when there was nothing to find."""
        return 1.0 if self.tp + self.fn == 0 else self.tp / (self.tp + self.fn)


def landmark_threshold_px(beta: float, width: int, height: int) -> float:
    """The hit radius beta * min(H, W), pixels."""
    return float(beta) * float(min(width, height))


def match_landmarks(gt: Sequence[Landmark], pred: Sequence[Landmark],
                    threshold_px: float) -> LandmarkCounts:
    """One-to-one matching of one frame's landmarks (see the module docstring).

    Args:
        gt: ground-truth landmarks (name, x, y), pixels.
        pred: predicted landmarks (name, x, y), pixels.
        threshold_px: a matched pair is a hit when its distance is <= this, pixels.
    """
    tp = 0
    for name in {g[0] for g in gt} & {p[0] for p in pred}:
        g = np.array([[x, y] for n, x, y in gt if n == name], dtype=np.float64)
        p = np.array([[x, y] for n, x, y in pred if n == name], dtype=np.float64)
        d = np.linalg.norm(g[:, None, :] - p[None, :, :], axis=2)
        hit = d <= threshold_px
        if not hit.any():
            continue
        # a price above any sum of in-threshold distances: more hits always win
        big = (min(d.shape) + 1) * (max(threshold_px, 0.0) + 1.0)
        rows, cols = linear_sum_assignment(np.where(hit, d, big))
        tp += int(np.count_nonzero(hit[rows, cols]))
    return LandmarkCounts(tp=tp, fp=len(pred) - tp, fn=len(gt) - tp)


def landmark_f1(frames: Iterable[tuple[Sequence[Landmark], Sequence[Landmark]]],
                threshold_px: float) -> tuple[float, LandmarkCounts]:
    """Micro F1 over frames.

    Args:
        frames: per evaluated frame, (ground-truth landmarks, predicted landmarks).
        threshold_px: hit radius, pixels (see :func:`landmark_threshold_px`).
    Returns:
        (F1 in [0, 1], summed counts).
    """
    total = LandmarkCounts()
    for gt, pred in frames:
        total = total + match_landmarks(gt, pred, threshold_px)
    return total.f1, total
