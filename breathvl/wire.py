"""Conversions between the library's values and the wire contract (``breathvl.v1``).

The one place for every mapping, used by the services and by the client
(``breathvl-client``), so that units and frames stay those of ``common.proto``: mm,
camera-to-CT poses as position + unit quaternion (w, x, y, z), pixel coordinates with
the origin at the top-left pixel's corner, in the pixels of the frame as sent.

Every ``*_from_proto`` checks what comes off the wire and raises ``ValueError`` (or
:class:`~breathvl.errors.BadFrame` for images) with a message naming the bad field.
The ``*_dict`` helpers give the client's ``frames.jsonl`` records.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.registration.cost import CostWeights
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.v1 import common_pb2 as pb

MAX_FRAME_PIXELS = 4096 * 4096
"""Largest frame (width x height, px) accepted off the wire."""
IMAGE_FORMATS = ("jpeg", "png", "raw")
"""Frame encodings of :func:`encode_image` (``jpg`` is accepted for ``jpeg``)."""
_EXTENSIONS = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}


# -- poses and cameras ---------------------------------------------------------------
def pose_to_proto(pose: Pose) -> pb.Pose:
    """Camera-to-CT pose (mm) as position + the rotation's unit quaternion, with the
    sign scipy gives it (:attr:`Pose.quaternion_wxyz_as_computed`)."""
    w, x, y, z = pose.quaternion_wxyz_as_computed
    p = pose.position
    return pb.Pose(position=pb.Vec3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                   orientation=pb.Quaternion(w=float(w), x=float(x), y=float(y), z=float(z)))


def pose_from_proto(msg: pb.Pose) -> Pose:
    """Camera-to-CT pose (mm); the quaternion is normalized (:meth:`Pose.from_quaternion`).

    Raises ValueError for a non-finite position or quaternion, or a zero quaternion.
    """
    o = msg.orientation
    # the norm is summed in scipy's (x, y, z, w) order, as it always was: the
    # rotation matrices are bit-identical to those of earlier releases
    q = np.array([o.x, o.y, o.z, o.w])
    p = np.array([msg.position.x, msg.position.y, msg.position.z])
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))) or n < 1e-9:
        raise ValueError("pose needs a finite position and a non-zero quaternion")
    x, y, z, w = q / n
    return Pose.from_quaternion(p, np.array([w, x, y, z]))


def intrinsics_to_proto(k: Intrinsics) -> pb.CameraIntrinsics:
    """The camera: focal lengths and principal point in px, the frames' size, OpenCV
    distortion (k1 k2 p1 p2 k3)."""
    return pb.CameraIntrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width,
                               height=k.height, distortion=list(k.distortion))


def intrinsics_from_proto(msg: pb.CameraIntrinsics) -> Intrinsics:
    """The camera (no distortion when none is sent); raises ValueError naming the bad
    field."""
    dist = list(msg.distortion) or [0.0] * 5
    if len(dist) != 5:
        raise ValueError(f"camera distortion needs 5 coefficients (k1 k2 p1 p2 k3), "
                         f"got {len(dist)}")
    values = [msg.fx, msg.fy, msg.cx, msg.cy, *dist]
    if not all(math.isfinite(v) for v in values):
        raise ValueError("camera intrinsics must be finite numbers")
    if msg.width * msg.height > MAX_FRAME_PIXELS:
        raise ValueError(f"camera image size {msg.width}x{msg.height} is too large")
    return Intrinsics(fx=msg.fx, fy=msg.fy, cx=msg.cx, cy=msg.cy, width=int(msg.width),
                      height=int(msg.height), distortion=tuple(dist))  # type: ignore[arg-type]


# -- images and depth ----------------------------------------------------------------
def encode_image(frame: NDArray[np.uint8], fmt: str = "raw", quality: int = 95) -> pb.Image:
    """An (H, W, 3) uint8 RGB frame as an Image: ``raw`` (the RGB bytes, row-major),
    ``png`` (lossless) or ``jpeg`` (lossy, ``quality`` 0-100).

    Raises ValueError for a frame that is not (H, W, 3) or an unknown format.
    """
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be (H, W, 3) RGB, got shape {frame.shape}")
    if fmt == "raw":
        return pb.Image(raw=pb.RawImage(height=frame.shape[0], width=frame.shape[1],
                                        rgb=frame.tobytes()))
    ext = _EXTENSIONS.get(fmt)
    if ext is None:
        raise ValueError(f"unknown image format {fmt!r}: {', '.join(IMAGE_FORMATS)}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"cannot encode the frame as {fmt}")
    return pb.Image(encoded=buf.tobytes())


def decode_image(msg: pb.Image) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 RGB frame of an Image; raises BadFrame saying why."""
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        if not msg.encoded:
            raise BadFrame("empty encoded frame")
        img = cv2.imdecode(np.frombuffer(msg.encoded, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise BadFrame("frame is not a decodable JPEG or PNG image")
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    if kind == "raw":
        h, w = int(msg.raw.height), int(msg.raw.width)
        if h <= 0 or w <= 0 or h * w > MAX_FRAME_PIXELS:
            raise BadFrame(f"raw frame has an invalid size {w}x{h}")
        if len(msg.raw.rgb) != h * w * 3:
            raise BadFrame(f"raw frame of {w}x{h} needs {h * w * 3} RGB bytes, "
                           f"got {len(msg.raw.rgb)}")
        return np.frombuffer(msg.raw.rgb, dtype=np.uint8).reshape(h, w, 3)
    raise BadFrame("frame has no image data (set encoded or raw)")


def depth_to_proto(depth: NDArray[np.floating]) -> pb.DepthMap:
    """An (H, W) depth map (mm) as little-endian float32 bytes, row-major."""
    d = np.ascontiguousarray(depth, dtype="<f4")
    return pb.DepthMap(height=d.shape[0], width=d.shape[1], float32=d.tobytes())


def depth_from_proto(msg: pb.DepthMap) -> NDArray[np.float32]:
    """The (H, W) float32 depth map (mm); raises ValueError for a size that does not
    match the bytes."""
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0 or len(msg.float32) != h * w * 4:
        raise ValueError(f"depth map of {w}x{h} needs {h * w * 4} bytes, got {len(msg.float32)}")
    return np.frombuffer(msg.float32, dtype="<f4").reshape(h, w).astype(np.float32)


def response_to_proto(r: DepthResponse) -> pb.DepthResponse:
    return pb.DepthResponse(distance=r.distance, incidence=r.incidence, ray=r.ray)


def response_from_proto(msg: pb.DepthResponse) -> DepthResponse:
    return DepthResponse(float(msg.distance), float(msg.incidence), float(msg.ray))


def weights_to_proto(w: CostWeights) -> pb.CostWeights:
    return pb.CostWeights(depth=w.depth, landmarks=w.landmarks, centerline=w.centerline)


def weights_from_proto(msg: pb.CostWeights) -> CostWeights:
    return CostWeights(depth=msg.depth, landmarks=msg.landmarks, centerline=msg.centerline)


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
    """A proposal; a missing branch or rejection reason goes as the empty string."""
    return pb.SemanticProposal(
        branch=p.branch or "", insertion_depth=p.insertion_depth,
        landmarks=[pb.ProposedLandmark(name=lm.name, x=lm.x, y=lm.y) for lm in p.landmarks],
        description=p.description, confidence=p.confidence, frame=p.frame,
        latency_ms=p.latency_ms, backend=p.backend, rejected=p.rejected or "")


def proposal_from_proto(msg: pb.SemanticProposal) -> SemanticProposal:
    return SemanticProposal(
        branch=msg.branch or None, insertion_depth=msg.insertion_depth,
        landmarks=tuple(ProposedLandmark(lm.name, lm.x, lm.y) for lm in msg.landmarks),
        description=msg.description, confidence=msg.confidence, frame=int(msg.frame),
        latency_ms=msg.latency_ms, backend=msg.backend, rejected=msg.rejected or None)


# -- the client's frames.jsonl records -----------------------------------------------
def landmark_dicts(landmarks: Any) -> list[dict[str, Any]]:
    """``[{"name", "x", "y"}]`` (px) of repeated Landmark or ProposedLandmark."""
    return [{"name": lm.name, "x": float(lm.x), "y": float(lm.y)} for lm in landmarks]


def proposal_to_dict(msg: pb.SemanticProposal) -> dict[str, Any]:
    """The proposal as ``SemanticProposal.to_dict()`` of the library writes it in
    ``frames.jsonl`` (``branch`` and ``rejected`` are null when empty)."""
    return {"branch": msg.branch or None, "insertion_depth": float(msg.insertion_depth),
            "landmarks": landmark_dicts(msg.landmarks), "description": msg.description,
            "confidence": float(msg.confidence), "frame": int(msg.frame),
            "latency_ms": float(msg.latency_ms), "backend": msg.backend,
            "rejected": msg.rejected or None}


def finite_or_none(v: float) -> float | None:
    """NaN and infinities (e.g. the cost of a frame that was not registered) as None."""
    return float(v) if math.isfinite(v) else None
