"""The ``Track`` stream's answers as plain values: a ``PoseUpdate``'s tracking
quality and its ``frames.jsonl`` record, a ``SemanticProposal`` as the library's
``SemanticProposal.to_dict()``, and the session's start on a branch.
"""

from __future__ import annotations

import math
from typing import Any

from breathvl_wire.records import TRACKING_STATES, frame_record, landmark_dicts
from breathvl_wire.v1 import common_pb2 as pb
from breathvl_wire.v1 import tracking_pb2

QUALITY_FIELDS = ("tracking_state", "confidence", "position_spread_mm")
"""The PoseUpdate's (and the record's) fields of a frame's tracking quality."""


def _unit(v: float) -> float:
    return min(1.0, max(0.0, float(v)))


def quality_from_proto(msg: tracking_pb2.PoseUpdate) -> dict[str, Any] | None:
    """``{"tracking_state", "confidence", "position_spread_mm"}`` of a PoseUpdate
    (the confidence clamped to [0, 1], the spread to >= 0 mm, as the library's
    ``TrackingQuality``); None when ``tracking_state`` is empty.

    Raises ValueError for an unknown state, or a state without its confidence or
    spread, or with non-finite ones.
    """
    if not msg.tracking_state:
        return None
    if msg.tracking_state not in TRACKING_STATES:
        raise ValueError(f"tracking_state must be one of {', '.join(TRACKING_STATES)}, "
                         f"got {msg.tracking_state!r}")
    missing = [f for f in ("confidence", "position_spread_mm") if not msg.HasField(f)]
    if missing:
        raise ValueError(f"tracking_state {msg.tracking_state!r} without "
                         f"{' and '.join(missing)}")
    if not (math.isfinite(msg.confidence) and math.isfinite(msg.position_spread_mm)):
        raise ValueError("confidence and position_spread_mm must be finite numbers")
    return {"tracking_state": msg.tracking_state, "confidence": _unit(msg.confidence),
            "position_spread_mm": max(0.0, float(msg.position_spread_mm))}


def proposal_to_dict(msg: pb.SemanticProposal) -> dict[str, Any]:
    """The proposal as the library writes it in ``frames.jsonl``
    (``SemanticProposal.to_dict()`` of the proposal the message carries: ``branch``
    and ``rejected`` null when empty, depth and confidences clamped to [0, 1],
    ``branch_posterior`` null unless ``has_branch_posterior``,
    ``branch_insertion_depth`` null unless it has one too and it is not empty; a
    rejected proposal has no branch, confidence 0 and neither map)."""
    rejected = msg.rejected or None
    posterior = ({str(k): _unit(v) for k, v in msg.branch_posterior.items()}
                 if msg.has_branch_posterior else None)
    depths = ({str(k): _unit(v) for k, v in msg.branch_insertion_depth.items()}
              if msg.has_branch_posterior and msg.branch_insertion_depth else None)
    confidence = _unit(msg.confidence)
    branch = msg.branch or None
    if rejected is not None:
        branch, confidence, posterior, depths = None, 0.0, None, None
    return {"branch": branch, "insertion_depth": _unit(msg.insertion_depth),
            "landmarks": landmark_dicts(msg.landmarks), "description": msg.description,
            "confidence": confidence, "frame": int(msg.frame),
            "latency_ms": float(msg.latency_ms), "backend": msg.backend,
            "rejected": rejected, "branch_posterior": posterior,
            "branch_insertion_depth": depths}


def pose_update_record(msg: tracking_pb2.PoseUpdate, proposal: dict[str, Any] | None
                       ) -> dict[str, Any]:
    """The ``frames.jsonl`` record of a PoseUpdate (:func:`~breathvl_wire.records.
    frame_record`; ``proposal``: the one that reached this frame, as
    :func:`proposal_to_dict`). ValueError as :func:`quality_from_proto`."""
    return frame_record(
        t=msg.timestamp, frame=msg.frame, branch=msg.branch, insertion_depth=msg.insertion_depth,
        landmarks=msg.landmarks, semantic_valid=msg.semantic_valid, status=msg.status,
        cost=msg.cost, timing_ms=msg.latency_ms, proposal=proposal,
        quality=quality_from_proto(msg))


def branch_start_to_proto(branch: str, insertion_depth: float) -> tracking_pb2.TrackStart:
    """A session's start on ``branch`` at ``insertion_depth`` (in [0, 1])."""
    return tracking_pb2.TrackStart(branch=tracking_pb2.BranchStart(
        branch=branch, insertion_depth=float(insertion_depth)))
