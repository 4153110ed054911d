"""Conversions between the library's values and the wire contract (``breathvl.v1``,
the stubs of :mod:`breathvl_wire.v1`): the services' one boundary module.

What needs only numpy and protobuf lives in :mod:`breathvl_wire` (the client uses
it alone); this package converts to and from the library's types
(:mod:`.values`: poses, cameras, perception, proposals, quality, the start;
:mod:`.images`: frames with OpenCV; :mod:`.optics`: a real scope's optics), so
that units and frames stay those of ``common.proto``: mm, camera-to-CT poses as
position + unit quaternion (w, x, y, z), pixel coordinates with the origin at the
top-left pixel's corner, in the pixels of the frame as sent.

Every ``*_from_proto`` checks what comes off the wire and raises ``ValueError`` (or
:class:`~breathvl.errors.BadFrame` for images) with a message naming the bad field.
"""

from breathvl_wire.camera import FOCAL_RANGE, MAX_DISTORTION, MAX_FRAME_PIXELS, MIN_FRAME_SIDE
from breathvl_wire.records import finite_or_none, landmark_dicts
from breathvl_wire.tracking import proposal_to_dict
from services.common.wire.images import (
    IMAGE_FORMATS,
    MAX_FRAME_INDEX,
    decode_image,
    decode_image_cropped,
    decode_image_reduced,
    encode_image,
    encoded_size,
    frame_from_proto,
)
from services.common.wire.optics import (
    FOV_KINDS,
    MAX_POLYGON_POINTS,
    MAX_VIGNETTING_BINS,
    InlineFovMask,
    fov_from_proto,
    fov_to_proto,
    mask_to_png,
    optics_camera,
    optics_from_proto,
    optics_to_proto,
    vignetting_from_proto,
    vignetting_to_proto,
)
from services.common.wire.values import (
    ROTATION_TOLERANCE,
    context_from_proto,
    context_to_proto,
    depth_from_proto,
    depth_to_proto,
    intrinsics_from_proto,
    intrinsics_to_proto,
    landmark_from_proto,
    landmark_to_proto,
    lumen_from_proto,
    lumen_to_proto,
    pose_from_proto,
    pose_to_proto,
    poses_from_proto,
    poses_to_proto,
    proposal_from_proto,
    proposal_to_proto,
    quality_fields,
    quality_from_proto,
    refine_prior_from_proto,
    refine_prior_to_proto,
    response_from_proto,
    response_to_proto,
    start_from_proto,
    start_to_proto,
    weights_from_proto,
    weights_to_proto,
)

__all__ = [
    "FOCAL_RANGE", "FOV_KINDS", "IMAGE_FORMATS", "MAX_DISTORTION", "MAX_FRAME_INDEX",
    "MAX_FRAME_PIXELS", "MAX_POLYGON_POINTS", "MAX_VIGNETTING_BINS", "MIN_FRAME_SIDE",
    "ROTATION_TOLERANCE", "InlineFovMask", "context_from_proto", "context_to_proto",
    "decode_image", "decode_image_cropped", "decode_image_reduced", "depth_from_proto",
    "depth_to_proto", "encode_image", "encoded_size", "finite_or_none", "fov_from_proto",
    "fov_to_proto", "frame_from_proto", "intrinsics_from_proto", "intrinsics_to_proto",
    "landmark_dicts", "landmark_from_proto", "landmark_to_proto", "lumen_from_proto",
    "lumen_to_proto", "mask_to_png", "optics_camera", "optics_from_proto", "optics_to_proto",
    "pose_from_proto", "pose_to_proto", "poses_from_proto", "poses_to_proto",
    "proposal_from_proto", "proposal_to_dict", "proposal_to_proto", "quality_fields",
    "quality_from_proto", "refine_prior_from_proto", "refine_prior_to_proto",
    "response_from_proto", "response_to_proto", "start_from_proto",
    "start_to_proto", "vignetting_from_proto", "vignetting_to_proto", "weights_from_proto",
    "weights_to_proto",
]
