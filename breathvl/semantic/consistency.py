"""Using a semantic proposal: the consistency check δ_t, the semantic initial pose,
and the landmark consistency weights c_i (SPEC.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.tree import CenterlineTree
from breathvl.errors import UnknownBranch
from breathvl.geometry import Pose
from breathvl.perception.base import LandmarkDetection
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal

REASON_OK = "ok"
REASON_UNKNOWN_BRANCH = "unknown_branch"
REASON_LOW_CONFIDENCE = "low_confidence"
REASON_UNREACHABLE = "unreachable"
REJECTED_PREFIX = "rejected:"


@dataclass(frozen=True)
class ConsistencyResult:
    """Outcome of the consistency check.

    Attributes:
        valid: δ_t = 1: the proposal may seed the optimizer.
        reason: ``ok``, ``rejected:<why>`` (the backend could not answer),
            ``unknown_branch`` (no branch, or one the tree lacks), ``low_confidence``
            or ``unreachable`` (too many tree edges from the context's current branch).
    """

    valid: bool
    reason: str


def check_consistency(proposal: SemanticProposal, context: MotionContext | None,
                      tree: CenterlineTree, min_confidence: float = 0.5,
                      max_hops: int = 2) -> ConsistencyResult:
    """δ_t of SPEC.md: whether ``proposal`` may replace s_{t-1} as the optimizer's start.

    Valid only when the backend answered, its branch is in ``tree``, its confidence
    is at least ``min_confidence`` and the branch is at most ``max_hops`` tree edges
    from the context's current branch (:meth:`CenterlineTree.path_between`). With
    no context (``None`` or empty) reachability is not checked. Checks run in that
    order; the first failure is the reason.
    """
    if proposal.rejected is not None:
        return ConsistencyResult(False, REJECTED_PREFIX + proposal.rejected)
    if proposal.branch is None or proposal.branch not in tree:
        return ConsistencyResult(False, REASON_UNKNOWN_BRANCH)
    if proposal.confidence < min_confidence:
        return ConsistencyResult(False, REASON_LOW_CONFIDENCE)
    current = context.current if context is not None else None
    if current is not None and current in tree:
        hops = len(tree.path_between(current, proposal.branch)) - 1
        if hops > max_hops:
            return ConsistencyResult(False, REASON_UNREACHABLE)
    return ConsistencyResult(True, REASON_OK)


def semantic_initial_pose(tree: CenterlineTree, proposal: SemanticProposal,
                          last_pose: Pose) -> Pose:
    """s_t^0 of SPEC.md: the centerline point at fraction ``p`` along the proposed
    branch, with the rotation of the last optimized pose ``last_pose``.

    Raises UnknownBranch when the proposal has no branch or one the tree lacks.
    """
    if proposal.branch is None:
        raise UnknownBranch(f"semantic proposal of frame {proposal.frame} has no branch "
                            f"({proposal.rejected or 'no answer'}); start from s_(t-1)")
    position = tree.point_at_depth(proposal.branch, proposal.insertion_depth)
    return Pose(last_pose.rotation, np.asarray(position, dtype=np.float64))


def landmark_consistency_mask(detections: Sequence[LandmarkDetection],
                              proposal: SemanticProposal | None,
                              max_distance_px: float) -> NDArray[np.float64]:
    """c_i of SPEC.md for each detection, (N,) float64 in {0, 1}.

    c_i = 1 when the proposal reports a landmark of the same name within
    ``max_distance_px`` (frame pixels) of detection i, else 0. Where there is no
    valid proposal to compare with (``None``, or one the backend rejected) every
    c_i = 1: the detector is then trusted alone. Pass ``None`` for a proposal that
    failed :func:`check_consistency`. Detections with ``source == "lumen"``
    (tracked lumens, SPEC.md's second landmark source) are not subject to the
    semantic check and get 1.
    """
    n = len(detections)
    if proposal is None or proposal.rejected is not None:
        return np.ones(n)
    out = np.zeros(n)
    for i, det in enumerate(detections):
        if det.source == "lumen":
            out[i] = 1.0
            continue
        for lm in proposal.landmarks:
            if lm.name == det.name and np.hypot(lm.x - det.x, lm.y - det.y) <= max_distance_px:
                out[i] = 1.0
                break
    return out


def keep_landmarks(detections: Sequence[LandmarkDetection], mask: NDArray[np.float64],
                   threshold: float = 0.5) -> list[LandmarkDetection]:
    """The detections with visibility × c_i > ``threshold`` (SPEC.md: 0.5), in order."""
    m = np.asarray(mask, dtype=np.float64).reshape(-1)
    if len(m) != len(detections):
        raise ValueError(f"{len(m)} consistency weights for {len(detections)} detections")
    return [d for d, c in zip(detections, m, strict=True) if d.visibility * c > threshold]
