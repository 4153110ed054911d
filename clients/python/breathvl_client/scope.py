"""A case's ``camera.json`` as the client sends it: the camera (``K``, ``distortion``,
``width``, ``height``), the video's ``fps`` and a real scope's ``optics`` block
(``crop``, ``fov``, ``vignetting``, ``not_estimated``; docs/formats.md), checked
and turned into the ``OpenSession`` fields. A mask field of view (an image beside
camera.json, non-zero inside) goes as the bytes of an 8-bit grey PNG.

Every problem is a :class:`~breathvl_client.errors.UsageError` of one line naming
the file and the field. The gateway checks the same fields again.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from breathvl_client.errors import UsageError
from breathvl_wire import optics as wo
from breathvl_wire.camera import Camera
from breathvl_wire.v1 import common_pb2 as pb

OPTICS_FIELDS = ("crop", "fov", "vignetting", "not_estimated")
CAMERA_FIELDS = ("K", "width", "height", "fps")
"""What a camera.json needs for tracking (``distortion`` defaults to none)."""
HOW_TO_GET_K = ("measure K with `breathvl camera calibrate --checkerboard IMAGES_OR_VIDEO "
                "--out camera.json`, or merge the optics into the case's camera.json with "
                "`breathvl camera calibrate --video V --into camera.json` (docs/real-scopes.md)")
"""The fix for a camera.json without K (as the library says it)."""


@dataclass(frozen=True)
class Scope:
    """What ``camera.json`` says.

    Attributes:
        camera: the camera of the scope's view (the cropped frame with a crop).
        fps: the video's frame rate, frames/s.
        optics: the ``optics`` block as sent (``OpenSession.optics``), None without one.
    """

    camera: Camera
    fps: float
    optics: pb.ScopeOptics | None = None

    @property
    def crop(self) -> tuple[int, int, int, int] | None:
        """(x, y, width, height) px of the recorded frame that is the scope's view."""
        if self.optics is None or not self.optics.HasField("crop"):
            return None
        c = self.optics.crop
        return int(c.x), int(c.y), int(c.width), int(c.height)


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise UsageError(f"{path}: not JSON: {e}") from None
    if not isinstance(d, dict):
        raise UsageError(f"{path}: a camera description is a JSON object")
    return d


def _number(path: Path, name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise UsageError(f"{path}: {name} must be a finite number, got {v!r}")
    return float(v)


def _whole(path: Path, name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v):
        raise UsageError(f"{path}: {name} must be a whole number, got {v!r}")
    return int(v)


def _camera(path: Path, d: dict[str, Any]) -> tuple[Camera, float]:
    if not any(k in d for k in CAMERA_FIELDS):
        what = "only a scope's optics block" if "optics" in d else "no camera"
        raise UsageError(f"{path} holds {what} (no K, width, height, fps), and tracking "
                         f"needs the camera matrix: {HOW_TO_GET_K}")
    missing = [k for k in CAMERA_FIELDS if k not in d]
    if missing:
        raise UsageError(f"{path}: invalid camera description: missing {', '.join(missing)}")
    k = d["K"]
    if not (isinstance(k, list) and len(k) == 3
            and all(isinstance(row, list) and len(row) == 3 for row in k)):
        raise UsageError(f"{path}: K must be a 3x3 camera matrix (px), got {k!r}")
    m = [[_number(path, f"K[{i}][{j}]", v) for j, v in enumerate(row)]
         for i, row in enumerate(k)]
    dist = d.get("distortion", [0.0] * 5)
    if not isinstance(dist, list) or len(dist) != 5:
        raise UsageError(f"{path}: distortion needs 5 coefficients (k1 k2 p1 p2 k3), "
                         f"got {dist!r}")
    d0, d1, d2, d3, d4 = (_number(path, "distortion", v) for v in dist)
    width, height = _whole(path, "width", d["width"]), _whole(path, "height", d["height"])
    fps = _number(path, "fps", d["fps"])
    if width <= 0 or height <= 0:
        raise UsageError(f"{path}: the image size must be positive, got {width}x{height}")
    if fps <= 0:
        raise UsageError(f"{path}: fps must be positive, got {fps:g}")
    if m[0][0] <= 0 or m[1][1] <= 0:
        raise UsageError(f"{path}: the focal lengths must be positive, got "
                         f"fx={m[0][0]:g}, fy={m[1][1]:g}")
    return Camera(fx=m[0][0], fy=m[1][1], cx=m[0][2], cy=m[1][2], width=width, height=height,
                  distortion=(d0, d1, d2, d3, d4)), fps


def read_scope(path: str | Path) -> Scope:
    """camera.json -> the camera, the fps and the optics (see the module docstring)."""
    p = Path(path)
    d = _read_json(p)
    camera, fps = _camera(p, d)
    block = d.get("optics")
    optics = _optics(p, block, camera) if block else None
    return Scope(camera, fps, optics)


def _optics(path: Path, block: Any, camera: Camera) -> pb.ScopeOptics:
    if not isinstance(block, dict):
        raise UsageError(f"{path}: optics must be an object, got {type(block).__name__}")
    unknown = sorted(set(block) - set(OPTICS_FIELDS))
    if unknown:
        raise UsageError(f"{path}: unknown optics fields {unknown} ({', '.join(OPTICS_FIELDS)})")
    crop = _crop(path, block["crop"]) if block.get("crop") is not None else None
    if crop is not None and crop[2:] != (camera.width, camera.height):
        raise UsageError(f"{path}: the crop is {crop[2]}x{crop[3]} px but the camera "
                         f"{camera.width}x{camera.height}: the camera describes the cropped "
                         f"frame")
    fov = _fov(path, block["fov"], camera) if "fov" in block else None
    vignetting = _vignetting(path, block["vignetting"]) if "vignetting" in block else None
    not_estimated = block.get("not_estimated", {})
    if not isinstance(not_estimated, dict):
        raise UsageError(f"{path}: optics.not_estimated must be an object")
    return wo.optics_to_proto(crop, fov, vignetting,
                              {str(k): str(v) for k, v in not_estimated.items()})


def _crop(path: Path, crop: Any) -> tuple[int, int, int, int]:
    if not isinstance(crop, list) or len(crop) != 4:
        raise UsageError(f"{path}: optics.crop must be [x, y, width, height], got {crop!r}")
    x, y, w, h = (_whole(path, "optics.crop", v) for v in crop)
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise UsageError(f"{path}: optics.crop {[x, y, w, h]} must be [x >= 0, y >= 0, "
                         f"width > 0, height > 0]")
    return x, y, w, h


def _fov(path: Path, fov: Any, camera: Camera) -> pb.FieldOfView:
    if not isinstance(fov, dict) or "kind" not in fov:
        raise UsageError(f"{path}: optics.fov must be an object with a kind, got {fov!r}")
    kind = fov["kind"]
    try:
        if kind == "full":
            return wo.fov_to_proto("full")
        if kind == "circle":
            cx, cy, r = (_number(path, f"optics.fov.{k}", fov[k]) for k in ("cx", "cy", "r"))
            if r <= 0:
                raise UsageError(f"{path}: optics.fov: a circular field of view needs a "
                                 f"radius r > 0")
            return wo.fov_to_proto("circle", circle=(cx, cy, r))
        if kind == "polygon":
            pts = [(_number(path, "optics.fov.points", x), _number(path, "optics.fov.points", y))
                   for x, y in fov["points"]]
            if len(pts) < 3:
                raise UsageError(f"{path}: optics.fov: a polygonal field of view needs at "
                                 f"least 3 points")
            return wo.fov_to_proto("polygon", points=pts)
        if kind == "mask":
            mask = Path(str(fov["file"]))
            if not mask.is_absolute():
                mask = path.parent / mask
            return wo.fov_to_proto("mask", mask_png=mask_png(mask, camera.width,
                                                             camera.height))
    except (KeyError, TypeError, ValueError) as e:
        raise UsageError(f"{path}: invalid optics.fov {fov!r}: {e}") from None
    raise UsageError(f"{path}: unknown optics.fov kind {kind!r} (full, circle, polygon, mask)")


def mask_png(mask: Path, width: int, height: int) -> bytes:
    """The mask image as an 8-bit grey PNG (255 inside, 0 outside) of the cropped
    frame's size; UsageError for a missing or unreadable image or another size."""
    img = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise UsageError(f"field-of-view mask {mask} is missing or not an image")
    if img.shape != (height, width):
        raise UsageError(f"field-of-view mask {mask} is {img.shape[1]}x{img.shape[0]} px, "
                         f"the frame {width}x{height}")
    ok, buf = cv2.imencode(".png", np.where(img > 0, 255, 0).astype(np.uint8))
    if not ok:
        raise UsageError(f"field-of-view mask {mask}: cannot encode it as PNG")
    return bytes(buf.tobytes())


def _vignetting(path: Path, v: Any) -> pb.Vignetting:
    try:
        centre = (_number(path, "optics.vignetting.centre", v["centre"][0]),
                  _number(path, "optics.vignetting.centre", v["centre"][1]))
        radii = [_number(path, "optics.vignetting.radii_px", r) for r in v["radii_px"]]
        gain = [_number(path, "optics.vignetting.gain", g) for g in v["gain"]]
        frames = _whole(path, "optics.vignetting.frames", v.get("frames", 0))
    except (KeyError, TypeError, IndexError) as e:
        raise UsageError(f"{path}: invalid optics.vignetting: {e}") from None
    if len(radii) < 2 or len(radii) != len(gain):
        raise UsageError(f"{path}: optics.vignetting needs as many radii as gains, at least 2")
    if any(b <= a for a, b in zip(radii, radii[1:], strict=False)):
        raise UsageError(f"{path}: optics.vignetting radii must increase")
    if any(not 0.0 < g <= 1.0 for g in gain):
        raise UsageError(f"{path}: optics.vignetting gains must be in (0, 1]")
    return wo.vignetting_to_proto(centre, radii, gain, frames)


def fov_mask_file(path: str | Path) -> Path | None:
    """The mask image a camera.json's ``optics.fov`` names (relative to its folder),
    None for another field of view or none; the file needs no camera matrix for this
    (``breathvl camera fov`` writes the block alone)."""
    p = Path(path)
    fov = (_read_json(p).get("optics") or {}).get("fov")
    if not isinstance(fov, dict) or fov.get("kind") != "mask" or "file" not in fov:
        return None
    mask = Path(str(fov["file"]))
    return mask if mask.is_absolute() else p.parent / mask
