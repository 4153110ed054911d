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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.errors import BadFrame, InvalidCase
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting, crop_fits
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.perception.working import reduce_frame
from breathvl.registration.cost import CostWeights
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.start import StartHint
from breathvl.v1 import common_pb2 as pb
from breathvl.v1 import tracking_pb2

MAX_FRAME_PIXELS = 4096 * 4096
"""Largest frame (width x height, px) accepted off the wire."""
MIN_FRAME_SIDE = 8
"""Smallest camera width or height (px) accepted off the wire."""
FOCAL_RANGE = (0.05, 50.0)
"""Focal lengths accepted off the wire, as multiples of the image's larger side (px):
fields of view from about 1 to about 170 degrees; smaller values are intrinsics in
normalized units, not pixels."""
MAX_DISTORTION = 100.0
"""Largest absolute distortion coefficient accepted off the wire."""
MAX_FRAME_INDEX = 2**63 - 1
"""Largest frame index accepted off the wire (proposals carry it as an int64)."""
IMAGE_FORMATS = ("jpeg", "png", "raw")
"""Frame encodings of :func:`encode_image` (``jpg`` is accepted for ``jpeg``)."""
_EXTENSIONS = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}


# -- poses and cameras ---------------------------------------------------------------
def pose_to_proto(pose: Pose) -> pb.Pose:
    """Camera-to-CT pose (mm) as position + the rotation's unit quaternion, with the
    sign scipy gives it (:attr:`Pose.quaternion_wxyz_as_computed`), and the rotation
    matrix itself (``rotation``: the pose crosses the wire bit for bit)."""
    w, x, y, z = pose.quaternion_wxyz_as_computed
    p = pose.position
    return pb.Pose(position=pb.Vec3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                   orientation=pb.Quaternion(w=float(w), x=float(x), y=float(y), z=float(z)),
                   rotation=np.asarray(pose.rotation, dtype=np.float64).ravel().tolist())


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


ROTATION_TOLERANCE = 1e-6
"""Largest |RᵀR - I| and |det R - 1| of a ``rotation`` the wire takes as it is."""


def poses_from_proto(msgs: Sequence[pb.Pose]) -> list[Pose]:
    """:func:`pose_from_proto` of each message (the same poses), the rotation
    matrices checked in one numpy call when every message carries one. Raises
    ValueError as :func:`pose_from_proto`."""
    if not msgs or not all(len(m.rotation) == 9 for m in msgs):
        return [pose_from_proto(m) for m in msgs]
    rot = np.array([v for m in msgs for v in m.rotation], dtype=np.float64).reshape(-1, 3, 3)
    pos = np.array([(m.position.x, m.position.y, m.position.z) for m in msgs],
                   dtype=np.float64)
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(pos))):
        raise ValueError("pose rotation needs 9 finite values (row-major 3x3) and a "
                         "finite position")
    gram = np.einsum("nji,njk->nik", rot, rot)
    if np.abs(gram - np.eye(3)).max() > ROTATION_TOLERANCE or \
            np.abs(np.linalg.det(rot) - 1.0).max() > ROTATION_TOLERANCE:
        raise ValueError("pose rotation is not a rotation matrix")
    return [Pose(r, p) for r, p in zip(rot, pos, strict=True)]


def pose_from_proto(msg: pb.Pose) -> Pose:
    """Camera-to-CT pose (mm): the ``rotation`` matrix when sent (exactly), else the
    quaternion, normalized (:meth:`Pose.from_quaternion`).

    Raises ValueError for a non-finite position or quaternion, a zero quaternion, or
    a ``rotation`` that is not 9 finite values of a rotation matrix.
    """
    o = msg.orientation
    p = np.array([msg.position.x, msg.position.y, msg.position.z])
    if msg.rotation:
        rot = np.array(msg.rotation, dtype=np.float64)
        if rot.shape != (9,) or not (np.all(np.isfinite(rot)) and np.all(np.isfinite(p))):
            raise ValueError("pose rotation needs 9 finite values (row-major 3x3) and a "
                             "finite position")
        rot = rot.reshape(3, 3)
        if np.abs(rot.T @ rot - np.eye(3)).max() > ROTATION_TOLERANCE or \
                abs(np.linalg.det(rot) - 1.0) > ROTATION_TOLERANCE:
            raise ValueError("pose rotation is not a rotation matrix")
        return Pose(rot, p)
    # the norm is summed in scipy's (x, y, z, w) order, as it always was: the
    # rotation matrices are bit-identical to those of earlier releases
    q = np.array([o.x, o.y, o.z, o.w])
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
    field: a non-finite value, an image size outside [MIN_FRAME_SIDE, MAX_FRAME_PIXELS],
    focal lengths outside FOCAL_RANGE, a principal point outside the image, or a
    distortion coefficient beyond MAX_DISTORTION."""
    dist = list(msg.distortion) or [0.0] * 5
    if len(dist) != 5:
        raise ValueError(f"camera distortion needs 5 coefficients (k1 k2 p1 p2 k3), "
                         f"got {len(dist)}")
    for name, v in (("fx", msg.fx), ("fy", msg.fy), ("cx", msg.cx), ("cy", msg.cy)):
        if not math.isfinite(v):
            raise ValueError(f"camera intrinsics must be finite numbers, got {name}={v}")
    if not all(math.isfinite(v) for v in dist):
        raise ValueError(f"camera intrinsics must be finite numbers, got distortion={dist}")
    w, h = int(msg.width), int(msg.height)
    if min(w, h) < MIN_FRAME_SIDE:
        raise ValueError(f"camera image size {w}x{h} is too small: width and height must "
                         f"be at least {MIN_FRAME_SIDE} px")
    if w * h > MAX_FRAME_PIXELS:
        raise ValueError(f"camera image size {w}x{h} is too large (at most "
                         f"{MAX_FRAME_PIXELS} pixels)")
    lo, hi = FOCAL_RANGE[0] * max(w, h), FOCAL_RANGE[1] * max(w, h)
    for name, f in (("fx", msg.fx), ("fy", msg.fy)):
        if not lo <= f <= hi:
            raise ValueError(f"camera {name}={f:g} px is outside [{lo:g}, {hi:g}] px for a "
                             f"{w}x{h} image (focal lengths in pixels, not normalized)")
    for name, c, size in (("cx", msg.cx, w), ("cy", msg.cy, h)):
        if not 0.0 <= c <= size:
            raise ValueError(f"camera {name}={c:g} px is outside the {w}x{h} image "
                             f"([0, {size}] px)")
    if any(abs(v) > MAX_DISTORTION for v in dist):
        raise ValueError(f"camera distortion coefficients must be within "
                         f"+-{MAX_DISTORTION:g}, got {dist}")
    return Intrinsics(fx=msg.fx, fy=msg.fy, cx=msg.cx, cy=msg.cy, width=w, height=h,
                      distortion=tuple(dist))  # type: ignore[arg-type]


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


_NOT_DECODABLE = "frame is not a decodable JPEG or PNG image"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...);
# 0xC4 (Huffman tables), 0xC8 (reserved) and 0xCC (arithmetic coding) are not frames
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def encoded_size(data: bytes) -> tuple[int, int]:
    """(width, height) px that a JPEG or PNG says it has, read from its header without
    decoding it; raises BadFrame for anything else."""
    if data.startswith(_PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise BadFrame(f"{_NOT_DECODABLE} (PNG without its IHDR header)")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if not data.startswith(b"\xff\xd8"):
        raise BadFrame(f"{_NOT_DECODABLE} (neither a JPEG nor a PNG signature)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                break
            return (int.from_bytes(data[i + 7:i + 9], "big"),
                    int.from_bytes(data[i + 5:i + 7], "big"))
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header
            break
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    raise BadFrame(f"{_NOT_DECODABLE} (JPEG without a frame header)")


def _check_size(w: int, h: int, width: int | None, height: int | None, what: str) -> None:
    if w <= 0 or h <= 0 or w * h > MAX_FRAME_PIXELS:
        raise BadFrame(f"{what} has an invalid size {w}x{h} (at most {MAX_FRAME_PIXELS} "
                       "pixels)")
    if (width is not None and w != width) or (height is not None and h != height):
        raise BadFrame(f"frame is {w}x{h} px but the camera is {width}x{height} px")


def decode_image(msg: pb.Image, width: int | None = None,
                 height: int | None = None) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 RGB frame of an Image; raises BadFrame saying why.

    The size is checked before anything is decoded (from a JPEG's or PNG's header): at
    most MAX_FRAME_PIXELS, and exactly ``width`` x ``height`` when they are given.
    """
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        if not msg.encoded:
            raise BadFrame("empty encoded frame")
        _check_size(*encoded_size(msg.encoded), width, height, "encoded frame")
        try:
            img = cv2.imdecode(np.frombuffer(msg.encoded, dtype=np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            img = None
        if img is None:
            raise BadFrame(f"{_NOT_DECODABLE} (truncated or corrupt)")
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    if kind == "raw":
        h, w = int(msg.raw.height), int(msg.raw.width)
        _check_size(w, h, width, height, "raw frame")
        if len(msg.raw.rgb) != h * w * 3:
            raise BadFrame(f"raw frame of {w}x{h} needs {h * w * 3} RGB bytes, "
                           f"got {len(msg.raw.rgb)}")
        return np.frombuffer(msg.raw.rgb, dtype=np.uint8).reshape(h, w, 3)
    raise BadFrame("frame has no image data (set encoded or raw)")


_JPEG_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_image_reduced(msg: pb.Image, width: int, height: int,
                         factor: int) -> NDArray[np.uint8]:
    """The frame of an Image of ``width`` x ``height`` reduced by ``factor`` (1, 2, 4
    or 8): (height // factor, width // factor, 3) uint8 RGB. A JPEG is decoded at
    that scale directly (libjpeg's scaled decoding: at 1280×720 and factor 4 about a
    quarter of the full decoding's time; its pixels differ slightly from
    :func:`~breathvl.perception.working.reduce_frame` of the full decoding); any
    other image is decoded and reduced. BadFrame as :func:`decode_image` (the size
    is checked from the header first)."""
    if factor == 1:
        return decode_image(msg, width, height)
    data = msg.encoded if msg.WhichOneof("data") == "encoded" else b""
    if data[:2] != b"\xff\xd8" or factor not in _JPEG_REDUCED:
        return reduce_frame(decode_image(msg, width, height), factor)
    _check_size(*encoded_size(data), width, height, "encoded frame")
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _JPEG_REDUCED[factor])
    except cv2.error:
        img = None
    h, w = height // factor, width // factor
    if img is None or img.shape[0] < h or img.shape[1] < w:
        raise BadFrame(f"{_NOT_DECODABLE} (truncated or corrupt)")
    return np.asarray(cv2.cvtColor(np.ascontiguousarray(img[:h, :w]), cv2.COLOR_BGR2RGB),
                      dtype=np.uint8)


def frame_from_proto(msg: tracking_pb2.Frame, width: int | None = None,
                     height: int | None = None, factor: int = 1,
                     crop: tuple[int, int, int, int] | None = None
                     ) -> tuple[NDArray[np.uint8], int, float]:
    """(the (H, W, 3) uint8 RGB image, the index, the timestamp in s) of a ``Frame``;
    raises BadFrame for an index beyond MAX_FRAME_INDEX, a timestamp that is not a
    finite number, or an image :func:`decode_image` refuses. With ``factor`` > 1
    (and the camera's ``width`` and ``height``) the image is reduced by it
    (:func:`decode_image_reduced`). With a real scope's ``crop`` (x, y, width,
    height px of the frame as sent; its size the camera's) the image is that crop of
    the frame, reduced by ``factor`` (:func:`decode_image_cropped`)."""
    index = int(msg.index)
    if index > MAX_FRAME_INDEX:
        raise BadFrame(f"frame index {index} is too large (at most {MAX_FRAME_INDEX})")
    if not math.isfinite(msg.timestamp):
        raise BadFrame(f"frame timestamp must be a finite number of seconds, got "
                       f"{msg.timestamp}")
    if crop is not None:
        return decode_image_cropped(msg.image, crop, factor), index, float(msg.timestamp)
    if factor > 1:
        if width is None or height is None:
            raise ValueError("a reduced frame needs the camera's width and height")
        return decode_image_reduced(msg.image, width, height, factor), index, \
            float(msg.timestamp)
    return decode_image(msg.image, width, height), index, float(msg.timestamp)


def _check_crop(w: int, h: int, crop: tuple[int, int, int, int]) -> None:
    if w <= 0 or h <= 0 or w * h > MAX_FRAME_PIXELS:
        raise BadFrame(f"frame has an invalid size {w}x{h} (at most {MAX_FRAME_PIXELS} "
                       "pixels)")
    if not crop_fits(crop, w, h):
        raise BadFrame(f"frame is {w}x{h} px: it does not contain the optics' crop "
                       f"{list(crop)} (x, y, width, height; send the frames as recorded)")


def decode_image_cropped(msg: pb.Image, crop: tuple[int, int, int, int],
                         factor: int = 1) -> NDArray[np.uint8]:
    """The scope's view of a recorded frame: the ``crop`` (x, y, width, height, px
    of the frame as sent) of an Image, reduced by ``factor`` (1, 2, 4 or 8): an
    (height // factor, width // factor, 3) uint8 RGB array, as
    :func:`~breathvl.perception.working.reduce_frame` of
    :meth:`ScopeOptics.cropped <breathvl.io.optics.ScopeOptics.cropped>` gives it.

    The frame may have any size that contains the crop; that is checked from a
    JPEG's or PNG's header before anything is decoded (BadFrame otherwise, and as
    :func:`decode_image`). A JPEG whose crop starts on the reduced grid (x and y
    multiples of ``factor``) is decoded at that scale directly (libjpeg's scaled
    decoding, as :func:`decode_image_reduced`: its pixels differ slightly)."""
    x, y, w, h = crop
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        if not msg.encoded:
            raise BadFrame("empty encoded frame")
        fw, fh = encoded_size(msg.encoded)
    elif kind == "raw":
        fw, fh = int(msg.raw.width), int(msg.raw.height)
    else:
        raise BadFrame("frame has no image data (set encoded or raw)")
    _check_crop(fw, fh, crop)
    data = msg.encoded if kind == "encoded" else b""
    if (factor in _JPEG_REDUCED and data[:2] == b"\xff\xd8" and x % factor == 0
            and y % factor == 0):
        try:
            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _JPEG_REDUCED[factor])
        except cv2.error:
            img = None
        x0, y0, rw, rh = x // factor, y // factor, w // factor, h // factor
        if img is None or img.shape[0] < y0 + rh or img.shape[1] < x0 + rw:
            raise BadFrame(f"{_NOT_DECODABLE} (truncated or corrupt)")
        view = np.ascontiguousarray(img[y0:y0 + rh, x0:x0 + rw])
        return np.asarray(cv2.cvtColor(view, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    frame = decode_image(msg, fw, fh)
    cropped = np.ascontiguousarray(frame[y:y + h, x:x + w])
    return reduce_frame(cropped, factor) if factor > 1 else cropped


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
    return pb.CostWeights(depth=w.depth, landmarks=w.landmarks, centerline=w.centerline,
                          barrier=w.barrier)


def weights_from_proto(msg: pb.CostWeights) -> CostWeights:
    """The weights (``barrier`` 0 = off when a client does not send it)."""
    return CostWeights(depth=msg.depth, landmarks=msg.landmarks, centerline=msg.centerline,
                       barrier=msg.barrier)


# -- a real scope's optics -----------------------------------------------------------
FOV_KINDS = ("full", "circle", "polygon", "mask")
"""The field-of-view kinds of ``FieldOfView.kind`` (as camera.json's ``fov.kind``)."""
MAX_VIGNETTING_BINS = 4096
"""Most radii of a vignetting profile accepted off the wire."""
MAX_POLYGON_POINTS = 4096
"""Most vertices of a polygonal field of view accepted off the wire."""


@dataclass(frozen=True)
class InlineFovMask(FieldOfView):
    """A ``mask`` field of view whose image travels with it (``png``: the bytes of
    a PNG, as ``FieldOfView.mask_png`` carries it) instead of lying in a file beside
    camera.json. :func:`breathvl.io.case.write_scope` writes it as a file."""

    png: bytes = b""

    def __post_init__(self) -> None:
        if self.kind != "mask" or not self.png:
            raise InvalidCase("an inline field-of-view mask needs kind mask and its PNG "
                              "bytes")

    def mask(self, width: int, height: int) -> NDArray[np.bool_]:
        """(height, width) bool, True where the image is non-zero; InvalidCase for
        an image that does not decode or is of another size."""
        return _png_mask(self.png, width, height)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "mask", "file": "fov.png"}


def _png_mask(png: bytes, width: int, height: int) -> NDArray[np.bool_]:
    img = None
    if png.startswith(_PNG_SIGNATURE):
        try:
            img = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        except cv2.error:
            img = None
    if img is None:
        raise InvalidCase("the field-of-view mask is not a decodable PNG image")
    if img.shape != (height, width):
        raise InvalidCase(f"the field-of-view mask is {img.shape[1]}x{img.shape[0]} px, "
                          f"the frame {width}x{height}")
    return np.asarray(img > 0)


def _finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite numbers, got {list(values)}")


def mask_to_png(mask: NDArray[np.bool_]) -> bytes:
    """An (H, W) bool mask as the bytes of an 8-bit grey PNG (255 inside, 0 outside)."""
    ok, buf = cv2.imencode(".png", np.where(np.asarray(mask, dtype=bool), 255, 0)
                           .astype(np.uint8))
    if not ok:
        raise ValueError("cannot encode the field-of-view mask as PNG")
    return bytes(buf.tobytes())


def fov_to_proto(fov: FieldOfView, width: int, height: int) -> pb.FieldOfView:
    """A field of view of a ``width`` x ``height`` frame (the cropped frame): a
    ``mask`` goes as PNG bytes (its file read, InvalidCase when it is missing or of
    another size; an :class:`InlineFovMask` as its own bytes)."""
    if fov.kind == "circle":
        assert fov.circle is not None
        cx, cy, r = fov.circle
        return pb.FieldOfView(kind="circle", circle=pb.FovCircle(cx=cx, cy=cy, r=r))
    if fov.kind == "polygon":
        return pb.FieldOfView(kind="polygon", points=[pb.Vec2(x=x, y=y) for x, y in fov.points])
    if fov.kind == "mask":
        png = fov.png if isinstance(fov, InlineFovMask) else mask_to_png(fov.mask(width, height))
        return pb.FieldOfView(kind="mask", mask_png=png)
    return pb.FieldOfView(kind="full")


def fov_from_proto(msg: pb.FieldOfView, width: int, height: int) -> FieldOfView:
    """The field of view of a ``width`` x ``height`` frame (the cropped frame).
    Raises ValueError naming the field (``optics.fov...``): an unknown kind, a
    circle without a positive radius or wholly outside the frame, a polygon with
    fewer than 3 points (or more than MAX_POLYGON_POINTS) or wholly outside, a mask
    that is not a PNG of the frame's size or has no pixel inside, a non-finite
    number, or the fields of another kind set."""
    kind = msg.kind
    if kind not in FOV_KINDS:
        raise ValueError(f"optics.fov.kind must be one of {', '.join(FOV_KINDS)}, "
                         f"got {kind!r}")
    others = [f.name for f, _ in msg.ListFields()
              if f.name != "kind" and f.name != {"circle": "circle", "polygon": "points",
                                                 "mask": "mask_png"}.get(kind)]
    if others:
        raise ValueError(f"optics.fov: {', '.join(others)} set for a field of view of "
                         f"kind {kind!r}")
    if kind == "circle":
        if not msg.HasField("circle"):
            raise ValueError("optics.fov.circle: a circular field of view needs cx, cy and r")
        c = msg.circle
        _finite("optics.fov.circle", c.cx, c.cy, c.r)
        if c.r <= 0:
            raise ValueError(f"optics.fov.circle: the radius r must be > 0 px, got {c.r:g}")
        if c.cx + c.r <= 0 or c.cx - c.r >= width or c.cy + c.r <= 0 or c.cy - c.r >= height:
            raise ValueError(f"optics.fov.circle: the circle ({c.cx:g}, {c.cy:g}, r {c.r:g}) "
                             f"lies outside the {width}x{height} px frame")
        return FieldOfView("circle", circle=(float(c.cx), float(c.cy), float(c.r)))
    if kind == "polygon":
        n = len(msg.points)
        if not 3 <= n <= MAX_POLYGON_POINTS:
            raise ValueError(f"optics.fov.points: a polygonal field of view needs 3 to "
                             f"{MAX_POLYGON_POINTS} points, got {n}")
        pts = tuple((float(p.x), float(p.y)) for p in msg.points)
        _finite("optics.fov.points", *(v for pt in pts for v in pt))
        xs, ys = [x for x, _ in pts], [y for _, y in pts]
        if max(xs) <= 0 or min(xs) >= width or max(ys) <= 0 or min(ys) >= height:
            raise ValueError(f"optics.fov.points: the polygon lies outside the "
                             f"{width}x{height} px frame")
        return FieldOfView("polygon", points=pts)
    if kind == "mask":
        if not msg.mask_png:
            raise ValueError("optics.fov.mask_png: a mask field of view needs the mask's "
                             "PNG bytes")
        try:
            inside = _png_mask(msg.mask_png, width, height)
        except InvalidCase as e:
            raise ValueError(f"optics.fov.mask_png: {e}") from None
        if not inside.any():
            raise ValueError("optics.fov.mask_png: the mask has no pixel inside (non-zero)")
        return InlineFovMask("mask", png=bytes(msg.mask_png))
    return FieldOfView()


def vignetting_to_proto(v: Vignetting) -> pb.Vignetting:
    return pb.Vignetting(centre=pb.Vec2(x=v.centre[0], y=v.centre[1]), radii_px=list(v.radii),
                         gain=list(v.gain), frames=int(v.frames))


def vignetting_from_proto(msg: pb.Vignetting) -> Vignetting:
    """The profile; ValueError naming the field (``optics.vignetting...``): no
    centre, fewer than 2 radii (or more than MAX_VIGNETTING_BINS), as many gains as
    radii, radii increasing, gains in (0, 1], finite numbers."""
    if not msg.HasField("centre"):
        raise ValueError("optics.vignetting.centre: the profile needs its centre (x, y) px")
    _finite("optics.vignetting.centre", msg.centre.x, msg.centre.y)
    radii, gain = list(msg.radii_px), list(msg.gain)
    if not 2 <= len(radii) <= MAX_VIGNETTING_BINS:
        raise ValueError(f"optics.vignetting.radii_px: 2 to {MAX_VIGNETTING_BINS} radii, "
                         f"got {len(radii)}")
    if len(gain) != len(radii):
        raise ValueError(f"optics.vignetting.gain: one gain per radius: {len(gain)} gains "
                         f"for {len(radii)} radii")
    _finite("optics.vignetting.radii_px", *radii)
    if any(b <= a for a, b in zip(radii, radii[1:], strict=False)):
        raise ValueError("optics.vignetting.radii_px: the radii must increase")
    if not all(0.0 < g <= 1.0 for g in gain):  # NaN fails too
        raise ValueError("optics.vignetting.gain: every gain must be in (0, 1]")
    return Vignetting(centre=(float(msg.centre.x), float(msg.centre.y)), radii=tuple(radii),
                      gain=tuple(gain), frames=int(msg.frames))


def optics_camera(k: Intrinsics, optics_width: int, optics_height: int
                  ) -> tuple[Intrinsics, int]:
    """(the camera of the frames a request's optics describe, the power of two by
    which they were reduced to ``k``'s): ``(k, 1)`` when ``optics_width`` and
    ``optics_height`` are 0 or ``k``'s size, else ``k`` scaled up by that factor
    (the inverse of :func:`~breathvl.perception.working.working_intrinsics`, exact:
    a power of two), of ``optics_width`` x ``optics_height``. Raises ValueError
    unless ``k`` is that size reduced by a power of two, or for a size over
    MAX_FRAME_PIXELS."""
    ow, oh = int(optics_width), int(optics_height)
    if (ow, oh) in ((0, 0), (k.width, k.height)):
        return k, 1
    if ow * oh > MAX_FRAME_PIXELS:
        raise ValueError(f"optics_width x optics_height {ow}x{oh} px is too large (at most "
                         f"{MAX_FRAME_PIXELS} pixels)")
    f = 2
    while f <= 64:
        if (ow // f, oh // f) == (k.width, k.height):
            return Intrinsics(fx=k.fx * f, fy=k.fy * f, cx=k.cx * f, cy=k.cy * f, width=ow,
                              height=oh, distortion=k.distortion), f
        f *= 2
    raise ValueError(f"optics_width x optics_height {ow}x{oh} px: the camera's "
                     f"{k.width}x{k.height} is not that size reduced by a power of two")


def optics_to_proto(optics: ScopeOptics, width: int, height: int) -> pb.ScopeOptics:
    """A scope's optics for a camera of ``width`` x ``height`` px (the cropped
    frame; a mask field of view is read and checked at that size, InvalidCase)."""
    msg = pb.ScopeOptics(not_estimated=dict(optics.not_estimated))
    if optics.crop is not None:
        x, y, w, h = optics.crop
        msg.crop.CopyFrom(pb.PixelRect(x=x, y=y, width=w, height=h))
    if optics.fov is not None:
        msg.fov.CopyFrom(fov_to_proto(optics.fov, width, height))
    if optics.vignetting is not None:
        msg.vignetting.CopyFrom(vignetting_to_proto(optics.vignetting))
    return msg


def optics_from_proto(msg: pb.ScopeOptics, width: int, height: int) -> ScopeOptics:
    """The optics of a camera of ``width`` x ``height`` px (the cropped frame).

    Raises ValueError naming the field (``optics.crop: ...``): a crop whose width or
    height is not the camera's, or whose far corner is beyond the largest frame
    (MAX_FRAME_PIXELS); a field of view :func:`fov_from_proto` refuses; a vignetting
    profile :func:`vignetting_from_proto` refuses.
    """
    crop = None
    if msg.HasField("crop"):
        c = msg.crop
        if (c.width, c.height) != (width, height):
            raise ValueError(f"optics.crop: the crop is {c.width}x{c.height} px but the "
                             f"camera {width}x{height}: the camera describes the cropped "
                             f"frame")
        if (c.x + c.width) * (c.y + c.height) > MAX_FRAME_PIXELS:
            raise ValueError(f"optics.crop: [{c.x}, {c.y}, {c.width}, {c.height}] lies "
                             f"outside the largest frame accepted ({MAX_FRAME_PIXELS} "
                             f"pixels)")
        crop = (int(c.x), int(c.y), int(c.width), int(c.height))
    fov = fov_from_proto(msg.fov, width, height) if msg.HasField("fov") else None
    vignetting = vignetting_from_proto(msg.vignetting) if msg.HasField("vignetting") else None
    return ScopeOptics(crop=crop, fov=fov, vignetting=vignetting,
                       not_estimated=dict(msg.not_estimated))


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
    spread.
    """
    if not msg.tracking_state:
        return None
    states = [s.value for s in TrackingState]
    if msg.tracking_state not in states:
        raise ValueError(f"tracking_state must be one of {', '.join(states)}, "
                         f"got {msg.tracking_state!r}")
    missing = [f for f in ("confidence", "position_spread_mm") if not msg.HasField(f)]
    if missing:
        raise ValueError(f"tracking_state {msg.tracking_state!r} without "
                         f"{' and '.join(missing)}")
    if not (math.isfinite(msg.confidence) and math.isfinite(msg.position_spread_mm)):
        raise ValueError("confidence and position_spread_mm must be finite numbers")
    return TrackingQuality(TrackingState(msg.tracking_state), msg.confidence,
                           msg.position_spread_mm)


def start_to_proto(start: StartHint) -> tracking_pb2.TrackStart:
    """A start hint: ``branch`` (with its insertion depth) or ``pose``."""
    if start.pose is not None:
        return tracking_pb2.TrackStart(pose=pose_to_proto(start.pose))
    return tracking_pb2.TrackStart(branch=tracking_pb2.BranchStart(
        branch=start.branch or "", insertion_depth=float(start.insertion_depth)))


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


# -- the client's frames.jsonl records -----------------------------------------------
def landmark_dicts(landmarks: Any) -> list[dict[str, Any]]:
    """``[{"name", "x", "y"}]`` (px) of repeated Landmark or ProposedLandmark."""
    return [{"name": lm.name, "x": float(lm.x), "y": float(lm.y)} for lm in landmarks]


def proposal_to_dict(msg: pb.SemanticProposal) -> dict[str, Any]:
    """The proposal as the library writes it in ``frames.jsonl``
    (``SemanticProposal.to_dict()``; ``branch`` and ``rejected`` are null when empty)."""
    return proposal_from_proto(msg).to_dict()


def finite_or_none(v: float) -> float | None:
    """NaN and infinities (e.g. the cost of a frame that was not registered) as None."""
    return float(v) if math.isfinite(v) else None
