"""Branch-level localization and insertion-depth metrics of SPEC.md.

Conventions (the sklearn ``average="macro", zero_division=0`` convention, with the
label set given explicitly):

* Classes: the union of the ground-truth branch names and the predicted (non-null)
  branch names over the evaluated frames.
* Per class c: precision = TP / (TP + FP), 0 when c is never predicted;
  recall = TP / (TP + FN), 0 when c never occurs in the ground truth;
  F1 = 2PR / (P + R), 0 when P + R = 0.
* Macro precision / recall / F1: the unweighted means of the per-class values (macro
  F1 is the mean of per-class F1, not the F1 of macro precision and recall).
* A frame with no predicted branch (``None``) is wrong: it counts as a false negative
  of its ground-truth class and as a false positive of no class.
* Accuracy: correct frames / evaluated frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ClassCounts:
    """Counts and scores of one branch class."""

    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float

    @property
    def support(self) -> int:
        """Ground-truth frames of this class."""
        return self.tp + self.fn


@dataclass(frozen=True)
class BranchMetrics:
    """Branch classification metrics of one sequence (values in [0, 1]; NaN with no frame).

    Attributes:
        accuracy: fraction of frames whose predicted branch equals the ground truth.
        precision, recall, f1: macro averages over ``classes``.
        frames: number of evaluated frames.
        per_class: counts and scores per branch name, in sorted name order.
    """

    accuracy: float
    precision: float
    recall: float
    f1: float
    frames: int
    per_class: dict[str, ClassCounts] = field(default_factory=dict)


def branch_metrics(gt: Sequence[str], pred: Sequence[str | None]) -> BranchMetrics:
    """Accuracy and macro precision / recall / F1 (conventions in the module docstring).

    Args:
        gt: N ground-truth branch names.
        pred: N predicted branch names, ``None`` where there is no prediction.
    """
    if len(gt) != len(pred):
        raise ValueError(f"{len(gt)} ground-truth branches for {len(pred)} predictions")
    n = len(gt)
    if n == 0:
        nan = float("nan")
        return BranchMetrics(nan, nan, nan, nan, 0, {})
    classes = sorted(set(gt) | {p for p in pred if p is not None})
    per_class: dict[str, ClassCounts] = {}
    for c in classes:
        tp = sum(1 for g, p in zip(gt, pred, strict=True) if g == c and p == c)
        fp = sum(1 for g, p in zip(gt, pred, strict=True) if g != c and p == c)
        fn = sum(1 for g, p in zip(gt, pred, strict=True) if g == c and p != c)
        prec = tp / (tp + fp) if tp + fp else 0.0
        rec = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        per_class[c] = ClassCounts(tp, fp, fn, prec, rec, f1)
    correct = sum(1 for g, p in zip(gt, pred, strict=True) if p is not None and g == p)
    return BranchMetrics(
        accuracy=correct / n,
        precision=float(np.mean([v.precision for v in per_class.values()])),
        recall=float(np.mean([v.recall for v in per_class.values()])),
        f1=float(np.mean([v.f1 for v in per_class.values()])),
        frames=n, per_class=per_class)


def depth_errors(gt_branch: Sequence[str], gt_depth: Sequence[float | None],
                 pred_branch: Sequence[str | None],
                 pred_depth: Sequence[float | None]) -> tuple[float, float, int]:
    """MAE and RMSE of the normalized insertion depth p over frames whose branch is right.

    A frame enters when its predicted branch equals the ground truth and both depths
    are given (a correct branch with a null depth has no error to measure and is left
    out).

    Args:
        gt_branch, pred_branch: N branch names (predictions may be ``None``).
        gt_depth, pred_depth: N depths p in [0, 1] (unitless), ``None`` where absent.
    Returns:
        (mae, rmse, frames_used); mae and rmse are NaN when no frame qualifies.
    """
    n = len(gt_branch)
    if not (len(gt_depth) == len(pred_branch) == len(pred_depth) == n):
        raise ValueError("depth_errors needs four sequences of the same length")
    err = np.array([float(pd) - float(gd)
                    for gb, gd, pb, pd in zip(gt_branch, gt_depth, pred_branch, pred_depth,
                                              strict=True)
                    if pb is not None and pb == gb and gd is not None and pd is not None],
                   dtype=np.float64)
    if len(err) == 0:
        return float("nan"), float("nan"), 0
    return float(np.mean(np.abs(err))), float(np.sqrt(np.mean(err**2))), len(err)
