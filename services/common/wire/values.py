"""The library's values on the wire, both ways: poses, the camera, depth maps,
landmarks, lumens, the motion context, proposals, cost weights, the tracking
quality and the session's start.

What needs only numpy and protobuf is :mod:`breathvl_wire`'s; this module adds the
library's types (and scipy's quaternions, as ``Pose`` computes them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.registration.cost import CostWeights
from breathvl.registration.refine_prior import RefinePrior, RotationPrior
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.start import StartHint
from breathvl_wire import poses as wp
from breathvl_wire import tracking as wt
from breathvl_wire.camera import camera_from_proto, camera_to_proto
from breathvl_wire.images import depth_from_proto, depth_to_proto
from breathvl_wire.poses import ROTATION_TOLERANCE
from breathvl_wire.v1 import common_pb2 as pb
from breathvl_wire.v1 import registration_pb2, tracking_pb2

__all__ = ["ROTATION_TOLERANCE", "context_from_proto", "context_to_proto", "depth_from_proto",
           "depth_to_proto", "intrinsics_from_proto", "intrinsics_to_proto",
           "landmark_from_proto", "landmark_to_proto", "lumen_from_proto", "lumen_to_proto",
           "pose_from_proto", "pose_to_proto", "poses_from_proto", "poses_to_proto",
           "proposal_from_proto", "proposal_to_proto", "quality_fields",
           "quality_from_proto", "refine_prior_from_proto", "refine_prior_to_proto",
           "response_from_proto", "response_to_proto",
           "start_from_proto", "start_to_proto", "weights_from_proto", "weights_to_proto"]


# -- poses and cameras ---------------------------------------------------------------
def pose_to_proto(pose: Pose) -> pb.Pose:
    """Camera-to-CT pose (mm) as position + the rotation's unit quaternion, with the
    sign scipy gives it (:attr:`Pose.quaternion_wxyz_as_computed`), and the rotation
    matrix itself (``rotation``: the pose crosses the wire bit for bit)."""
    return wp.pose_to_proto(pose.rotation, pose.position, pose.quaternion_wxyz_as_computed)


def poses_to_proto(poses: Sequence[Pose]) -> list[pb.Pose]:
    """:func:`pose_to_proto` of each pose, the quaternions computed in one scipy call
    (the same values, bit for bit, as one call per pose)."""
    if not poses:
        return []
    rot = np.stack([np.asarray(p.rotation, dtype=np.float64) for p in poses])
    quats = Rotation.from_matrix(rot).as_quat()  # (N, 4) x, y, z, w
    out = []
    for pose, r, (x, y, z, w) in zip(poses, rot, quats.tolist(), strict=True):
        p = pose.position
        out.append(pb.Pose(position=pb.Vec3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                           orientation=pb.Quaternion(w=w, x=x, y=y, z=z),
                           rotation=r.ravel().tolist()))
    return out


def poses_from_proto(msgs: Sequence[pb.Pose]) -> list[Pose]:
    """:func:`pose_from_proto` of each message (the same poses), the rotation
    matrices checked in one numpy call when every message carries one. Raises
    ValueError as :func:`pose_from_proto`."""
    if not msgs or not all(len(m.rotation) == 9 for m in msgs):
        return [pose_from_proto(m) for m in msgs]
    rot = np.array([v for m in msgs for v in m.rotation], dtype=np.float64).reshape(-1, 3, 3)
    pos = np.array([(m.position.x, m.position.y, m.position.z) for m in msgs],
                   dtype=np.float64)
    wp.check_rotations(rot, pos)
    return [Pose(r, p) for r, p in zip(rot, pos, strict=True)]


def pose_from_proto(msg: pb.Pose) -> Pose:
    """Camera-to-CT pose (mm): the ``rotation`` matrix when sent (exactly), else the
    quaternion, normalized (:meth:`Pose.from_quaternion`).

    Raises ValueError for a non-finite position or quaternion, a zero quaternion, or
    a ``rotation`` that is not 9 finite values of a rotation matrix.
    """
    p = np.array([msg.position.x, msg.position.y, msg.position.z])
    if msg.rotation:
        return Pose(wp.check_rotation(msg.rotation, p), p)
    return Pose.from_quaternion(p, np.array(wp.unit_quaternion(msg)))


def intrinsics_to_proto(k: Intrinsics) -> pb.CameraIntrinsics:
    """The camera: focal lengths and principal point in px, the frames' size, OpenCV
    distortion (k1 k2 p1 p2 k3)."""
    return camera_to_proto(k)


def intrinsics_from_proto(msg: pb.CameraIntrinsics) -> Intrinsics:
    """The camera (no distortion when none is sent); ValueError naming the bad field
    (:func:`breathvl_wire.camera.camera_from_proto`)."""
    return Intrinsics(**asdict(camera_from_proto(msg)))


# -- perception, registration ---------------------------------------------------------
def response_to_proto(r: DepthResponse) -> pb.DepthResponse:
    return pb.DepthResponse(distance=r.distance, incidence=r.incidence, ray=r.ray)


def response_from_proto(msg: pb.DepthResponse) -> DepthResponse:
    return DepthResponse(float(msg.distance), float(msg.incidence), float(msg.ray))


def refine_prior_to_proto(prior: RefinePrior) -> registration_pb2.RefinePrior:
    """The refinement's prior; its rotations bit for bit (row-major doubles)."""
    msg = registration_pb2.RefinePrior(
        rotations=[registration_pb2.RotationPrior(
            rotation=np.asarray(r.rotation, dtype=np.float64).ravel().tolist(), weight=r.weight)
            for r in prior.rotations],
        position_weight=prior.position_weight)
    if prior.position is not None:
        x, y, z = (float(v) for v in prior.position)
        msg.position.CopyFrom(pb.Vec3(x=x, y=y, z=z))
    return msg


def refine_prior_from_proto(msg: registration_pb2.RefinePrior) -> RefinePrior:
    """The refinement's prior; ValueError naming what is wrong (a rotation that is
    not 9 values, a negative weight, a position weight without a position)."""
    rotations = []
    for r in msg.rotations:
        if len(r.rotation) != 9:
            raise ValueError(f"a rotation prior needs 9 values, got {len(r.rotation)}")
        rotations.append(RotationPrior(np.asarray(r.rotation, dtype=np.float64).reshape(3, 3),
                                       float(r.weight)))
    position = None
    if msg.HasField("position"):
        position = np.array([msg.position.x, msg.position.y, msg.position.z], dtype=np.float64)
    return RefinePrior(tuple(rotations), position, float(msg.position_weight))


def weights_to_proto(w: CostWeights) -> pb.CostWeights:
    return pb.CostWeights(depth=w.depth, landmarks=w.landmarks, centerline=w.centerline,
                          barrier=w.barrier)


def weights_from_proto(msg: pb.CostWeights) -> CostWeights:
    """The weights (``barrier`` 0 = off when a client does not send it)."""
    return CostWeights(depth=msg.depth, landmarks=msg.landmarks, centerline=msg.centerline,
                       barrier=msg.barrier)


# -- landmarks, lumens, proposals ----------------------------------------------------
def landmark_to_proto(d: LandmarkDetection) -> pb.Landmark:
    return pb.Landmark(name=d.name, x=d.x, y=d.y, visibility=d.visibility, source=d.source)


def landmark_from_proto(msg: pb.Landmark) -> LandmarkDetection:
    """A detection (px); an empty ``source`` is ``model``."""
    return LandmarkDetection(msg.name, float(msg.x), float(msg.y), float(msg.visibility),
                             msg.source or "model")


def lumen_to_proto(lumen: Lumen) -> pb.Lumen:
    """An untracked lumen (``track_id`` is its index, ``parent_id`` its parent's)."""
    return pb.Lumen(index=lumen.track_id, x=lumen.x, y=lumen.y, area=lumen.area,
                    level=lumen.level,
                    parent=-1 if lumen.parent_id is None else lumen.parent_id,
                    darkness=lumen.darkness)


def lumen_from_proto(msg: pb.Lumen) -> Lumen:
    return Lumen(track_id=int(msg.index), x=float(msg.x), y=float(msg.y), area=float(msg.area),
                 level=int(msg.level), parent_id=None if msg.parent < 0 else int(msg.parent),
                 darkness=float(msg.darkness), age=0)


def context_to_proto(c: MotionContext) -> pb.MotionContext:
    return pb.MotionContext(branches=list(c.branches))


def context_from_proto(msg: pb.MotionContext) -> MotionContext:
    return MotionContext(tuple(msg.branches))


def proposal_to_proto(p: SemanticProposal) -> pb.SemanticProposal:
    """A proposal; a missing branch or rejection reason goes as the empty string, a
    missing ``branch_posterior`` as ``has_branch_posterior`` false."""
    posterior = p.branch_posterior
    return pb.SemanticProposal(
        branch=p.branch or "", insertion_depth=p.insertion_depth,
        landmarks=[pb.ProposedLandmark(name=lm.name, x=lm.x, y=lm.y) for lm in p.landmarks],
        description=p.description, confidence=p.confidence, frame=p.frame,
        latency_ms=p.latency_ms, backend=p.backend, rejected=p.rejected or "",
        branch_posterior=posterior or {}, has_branch_posterior=posterior is not None,
        branch_insertion_depth=p.branch_insertion_depth or {})


def proposal_from_proto(msg: pb.SemanticProposal) -> SemanticProposal:
    """The proposal; ``branch_posterior`` is None unless ``has_branch_posterior``, and
    ``branch_insertion_depth`` None unless it has one too and the map is not empty."""
    return SemanticProposal(
        branch=msg.branch or None, insertion_depth=msg.insertion_depth,
        landmarks=tuple(ProposedLandmark(lm.name, lm.x, lm.y) for lm in msg.landmarks),
        description=msg.description, confidence=msg.confidence, frame=int(msg.frame),
        latency_ms=msg.latency_ms, backend=msg.backend, rejected=msg.rejected or None,
        branch_posterior=dict(msg.branch_posterior) if msg.has_branch_posterior else None,
        branch_insertion_depth=(dict(msg.branch_insertion_depth)
                                if msg.has_branch_posterior and msg.branch_insertion_depth
                                else None))


# -- tracking quality and the session's start ---------------------------------------
def quality_fields(q: TrackingQuality | None) -> dict[str, Any]:
    """The ``PoseUpdate`` fields of a frame's quality (``tracking_state``,
    ``confidence``, ``position_spread_mm``): none for None (the state then reads
    ``""`` and the two numbers are absent, ``HasField`` false)."""
    return {} if q is None else q.to_dict()


def quality_from_proto(msg: tracking_pb2.PoseUpdate) -> TrackingQuality | None:
    """The quality a ``PoseUpdate`` carries; None when ``tracking_state`` is empty.

    Raises ValueError for an unknown state, or a state without its confidence or
    spread (:func:`breathvl_wire.tracking.quality_from_proto`).
    """
    q = wt.quality_from_proto(msg)
    if q is None:
        return None
    return TrackingQuality(TrackingState(q["tracking_state"]), q["confidence"],
                           q["position_spread_mm"])


def start_to_proto(start: StartHint) -> tracking_pb2.TrackStart:
    """A start hint: ``branch`` (with its insertion depth) or ``pose``."""
    if start.pose is not None:
        return tracking_pb2.TrackStart(pose=pose_to_proto(start.pose))
    return wt.branch_start_to_proto(start.branch or "", start.insertion_depth)


def start_from_proto(msg: tracking_pb2.TrackStart) -> StartHint:
    """The start hint of a ``TrackStart``. Raises ValueError naming the field: neither
    ``branch`` nor ``pose`` set, an empty branch name, an insertion depth outside
    [0, 1], a pose that :func:`pose_from_proto` refuses. Whether the branch is in
    the map is :meth:`StartHint.check`'s."""
    kind = msg.WhichOneof("start")
    if kind == "pose":
        try:
            return StartHint(pose=pose_from_proto(msg.pose))
        except ValueError as e:
            raise ValueError(f"start.pose: {e}") from None
    if kind == "branch":
        b = msg.branch
        if not b.branch:
            raise ValueError("start.branch: the branch name is empty")
        depth = float(b.insertion_depth)
        if not (math.isfinite(depth) and 0.0 <= depth <= 1.0):
            raise ValueError(f"start.branch: insertion_depth must be in [0, 1], got {depth}")
        return StartHint(branch=b.branch, insertion_depth=depth)
    raise ValueError("start: set branch (with insertion_depth) or pose")
