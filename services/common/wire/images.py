"""Frames on the wire as the library's (H, W, 3) uint8 RGB arrays (OpenCV encodes and
decodes JPEG and PNG; the checks and the raw encoding are :mod:`breathvl_wire.images`').

Every decoder checks the size before anything is decoded and raises
:class:`~breathvl.errors.BadFrame` saying why.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl.io.optics import crop_fits
from breathvl.perception.working import reduce_frame
from breathvl_wire import images as wi
from breathvl_wire.camera import MAX_FRAME_PIXELS
from breathvl_wire.images import IMAGE_FORMATS, MAX_FRAME_INDEX, BadImage
from breathvl_wire.v1 import common_pb2 as pb
from breathvl_wire.v1 import tracking_pb2

__all__ = ["IMAGE_FORMATS", "MAX_FRAME_INDEX", "decode_image", "decode_image_cropped",
           "decode_image_reduced", "encode_image", "encoded_size", "frame_from_proto"]

_EXTENSIONS = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}
_JPEG_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


def encode_image(frame: NDArray[np.uint8], fmt: str = "raw", quality: int = 95) -> pb.Image:
    """An (H, W, 3) uint8 RGB frame as an Image: ``raw`` (the RGB bytes, row-major),
    ``png`` (lossless) or ``jpeg`` (lossy, ``quality`` 0-100).

    Raises ValueError for a frame that is not (H, W, 3) or an unknown format.
    """
    if fmt == "raw":
        return wi.raw_image(frame)
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be (H, W, 3) RGB, got shape {frame.shape}")
    ext = _EXTENSIONS.get(fmt)
    if ext is None:
        raise ValueError(f"unknown image format {fmt!r}: {', '.join(IMAGE_FORMATS)}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"cannot encode the frame as {fmt}")
    return pb.Image(encoded=buf.tobytes())


def encoded_size(data: bytes) -> tuple[int, int]:
    """(width, height) px that a JPEG or PNG says it has, read from its header without
    decoding it; raises BadFrame for anything else."""
    try:
        return wi.encoded_size(data)
    except BadImage as e:
        raise BadFrame(str(e)) from None


def _check_size(w: int, h: int, width: int | None, height: int | None, what: str) -> None:
    try:
        wi.check_size(w, h, width, height, what)
    except BadImage as e:
        raise BadFrame(str(e)) from None


def _image_size(msg: pb.Image) -> tuple[int, int]:
    try:
        return wi.image_size(msg)
    except BadImage as e:
        raise BadFrame(str(e)) from None


def decode_image(msg: pb.Image, width: int | None = None,
                 height: int | None = None) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 RGB frame of an Image; raises BadFrame saying why.

    The size is checked before anything is decoded (from a JPEG's or PNG's header): at
    most MAX_FRAME_PIXELS, and exactly ``width`` x ``height`` when they are given.
    """
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        _check_size(*_image_size(msg), width, height, "encoded frame")
        try:
            img = cv2.imdecode(np.frombuffer(msg.encoded, dtype=np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            img = None
        if img is None:
            raise BadFrame(f"{wi.NOT_DECODABLE} (truncated or corrupt)")
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    if kind == "raw":
        try:
            return wi.raw_pixels(msg.raw, width, height)
        except BadImage as e:
            raise BadFrame(str(e)) from None
    raise BadFrame("frame has no image data (set encoded or raw)")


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
    if data[:2] != wi.JPEG_SIGNATURE or factor not in _JPEG_REDUCED:
        return reduce_frame(decode_image(msg, width, height), factor)
    _check_size(*encoded_size(data), width, height, "encoded frame")
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _JPEG_REDUCED[factor])
    except cv2.error:
        img = None
    h, w = height // factor, width // factor
    if img is None or img.shape[0] < h or img.shape[1] < w:
        raise BadFrame(f"{wi.NOT_DECODABLE} (truncated or corrupt)")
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
    try:
        index, timestamp = wi.frame_index_and_time(msg)
    except BadImage as e:
        raise BadFrame(str(e)) from None
    if crop is not None:
        return decode_image_cropped(msg.image, crop, factor), index, timestamp
    if factor > 1:
        if width is None or height is None:
            raise ValueError("a reduced frame needs the camera's width and height")
        return decode_image_reduced(msg.image, width, height, factor), index, timestamp
    return decode_image(msg.image, width, height), index, timestamp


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
    fw, fh = _image_size(msg)
    _check_crop(fw, fh, crop)
    data = msg.encoded if msg.WhichOneof("data") == "encoded" else b""
    if (factor in _JPEG_REDUCED and data[:2] == wi.JPEG_SIGNATURE and x % factor == 0
            and y % factor == 0):
        try:
            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _JPEG_REDUCED[factor])
        except cv2.error:
            img = None
        x0, y0, rw, rh = x // factor, y // factor, w // factor, h // factor
        if img is None or img.shape[0] < y0 + rh or img.shape[1] < x0 + rw:
            raise BadFrame(f"{wi.NOT_DECODABLE} (truncated or corrupt)")
        view = np.ascontiguousarray(img[y0:y0 + rh, x0:x0 + rw])
        return np.asarray(cv2.cvtColor(view, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    frame = decode_image(msg, fw, fh)
    cropped = np.ascontiguousarray(frame[y:y + h, x:x + w])
    return reduce_frame(cropped, factor) if factor > 1 else cropped
