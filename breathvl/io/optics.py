"""A real scope's optics: the ``"optics"`` block of camera.json.

A bronchoscope's image is not the renderer's: a recording may hold the scope's view
beside something else (a side-by-side video), the optics may show a circular or
octagonal field of view with black corners, and the image darkens strongly towards
the edge of that field (vignetting). :class:`ScopeOptics` holds what is known of a
scope (docs/formats.md):

- ``crop``: ``[x, y, width, height]`` px of the recording that is the scope's view;
  every other coordinate, and the camera matrix, are of the cropped frame.
- ``fov``: the field of view, a :class:`FieldOfView`: ``{"kind": "full"}``,
  ``{"kind": "circle", "cx", "cy", "r"}``, ``{"kind": "polygon", "points": [[x, y],
  ...]}`` or ``{"kind": "mask", "file": "fov.png"}`` (a grey image beside camera.json,
  non-zero = inside, the size of the cropped frame).
- ``vignetting``: a :class:`Vignetting`, the relative brightness of a uniform wall
  as a function of the distance to a centre.
- ``not_estimated``: what a calibration could not estimate, and why (a value absent
  from the block is unknown; a default is never written as if measured).

:mod:`breathvl.perception.optics` estimates the field of view and the vignetting
from the scope's own video (``breathvl camera fov`` / ``breathvl camera calibrate``).

Pixels: frame pixels of the cropped frame, origin at the top-left corner.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame, InvalidCase

FovKind = Literal["full", "circle", "polygon", "mask"]



@dataclass(frozen=True)
class FieldOfView:
    """Where the scope's image is, in the (cropped) frame.

    Attributes:
        kind: ``full`` (the whole frame), ``circle``, ``polygon`` or ``mask``.
        circle: (cx, cy, r) px, for ``circle``.
        points: polygon vertices (x, y) px, for ``polygon``.
        mask_file: path of the mask image, for ``mask`` (relative paths are
            relative to the camera.json that names it).
    """

    kind: FovKind = "full"
    circle: tuple[float, float, float] | None = None
    points: tuple[tuple[float, float], ...] = ()
    mask_file: Path | None = None

    def __post_init__(self) -> None:
        if self.kind == "circle" and (self.circle is None or self.circle[2] <= 0):
            raise InvalidCase("a circular field of view needs cx, cy and a radius r > 0")
        if self.kind == "polygon" and len(self.points) < 3:
            raise InvalidCase("a polygonal field of view needs at least 3 points")
        if self.kind == "mask" and self.mask_file is None:
            raise InvalidCase("a mask field of view needs a mask file")

    def mask(self, width: int, height: int) -> NDArray[np.bool_]:
        """(height, width) bool, True inside the field of view. Raises InvalidCase
        for a mask image that is missing, unreadable or of another size."""
        if self.kind == "full":
            return np.ones((height, width), dtype=bool)
        out = np.zeros((height, width), dtype=np.uint8)
        if self.kind == "circle":
            assert self.circle is not None
            cx, cy, r = self.circle
            yy, xx = np.mgrid[0:height, 0:width]
            return np.asarray(np.hypot(xx + 0.5 - cx, yy + 0.5 - cy) <= r)
        if self.kind == "polygon":
            pts = np.round(np.array(self.points) - 0.5).astype(np.int32)
            cv2.fillPoly(out, [pts], 1)
            return out.astype(bool)
        assert self.mask_file is not None
        img = cv2.imread(str(self.mask_file), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InvalidCase(f"field-of-view mask {self.mask_file} is missing or not an "
                              f"image")
        if img.shape != (height, width):
            raise InvalidCase(f"field-of-view mask {self.mask_file} is {img.shape[1]}x"
                              f"{img.shape[0]} px, the frame {width}x{height}")
        return np.asarray(img > 0)

    def to_dict(self) -> dict[str, Any]:
        if self.kind == "circle":
            assert self.circle is not None
            cx, cy, r = self.circle
            return {"kind": "circle", "cx": round(cx, 2), "cy": round(cy, 2), "r": round(r, 2)}
        if self.kind == "polygon":
            return {"kind": "polygon",
                    "points": [[round(x, 2), round(y, 2)] for x, y in self.points]}
        if self.kind == "mask":
            return {"kind": "mask", "file": str(self.mask_file)}
        return {"kind": "full"}

    @staticmethod
    def from_dict(d: dict[str, Any], base_dir: Path | None = None) -> FieldOfView:
        """Parse the ``fov`` block; InvalidCase naming what is wrong."""
        try:
            kind = d["kind"]
            if kind == "full":
                return FieldOfView()
            if kind == "circle":
                return FieldOfView("circle", circle=(float(d["cx"]), float(d["cy"]),
                                                     float(d["r"])))
            if kind == "polygon":
                pts = tuple((float(x), float(y)) for x, y in d["points"])
                return FieldOfView("polygon", points=pts)
            if kind == "mask":
                p = Path(str(d["file"]))
                if base_dir is not None and not p.is_absolute():
                    p = base_dir / p
                return FieldOfView("mask", mask_file=p)
        except (KeyError, TypeError, ValueError) as e:
            raise InvalidCase(f"invalid field of view {d!r}: {e}") from None
        raise InvalidCase(f"unknown field-of-view kind {kind!r} (full, circle, polygon, "
                          f"mask)")


@dataclass(frozen=True)
class Vignetting:
    """Relative brightness of a uniformly lit wall against the distance to a centre.

    Attributes:
        centre: (cx, cy) px of the cropped frame.
        radii: bin centres, px, increasing.
        gain: brightness at each radius relative to the brightest bin (max 1).
        frames: number of frames it was estimated from.
    """

    centre: tuple[float, float]
    radii: tuple[float, ...]
    gain: tuple[float, ...]
    frames: int

    def __post_init__(self) -> None:
        if len(self.radii) < 2 or len(self.radii) != len(self.gain):
            raise InvalidCase("a vignetting profile needs as many radii as gains, at least 2")
        if any(b <= a for a, b in zip(self.radii, self.radii[1:], strict=False)):
            raise InvalidCase("vignetting radii must increase")
        if any(not 0.0 < g <= 1.0 for g in self.gain):
            raise InvalidCase("vignetting gains must be in (0, 1]")

    def gain_map(self, width: int, height: int,
                 reference: tuple[int, int] | None = None) -> NDArray[np.float32]:
        """(height, width) float32: the profile at each pixel's centre (constant
        beyond the last radius). ``reference``: the (W, H) of the frames the profile
        was measured on, when the map is for frames of another size (each pixel's
        centre is scaled into the reference frame); default (width, height)."""
        rw, rh = reference or (width, height)
        cx, cy = self.centre
        yy, xx = np.mgrid[0:height, 0:width]
        r = np.hypot((xx + 0.5) * (rw / width) - cx, (yy + 0.5) * (rh / height) - cy)
        return np.interp(r, self.radii, self.gain).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"centre": [round(v, 2) for v in self.centre],
                "radii_px": [round(v, 2) for v in self.radii],
                "gain": [round(v, 4) for v in self.gain], "frames": int(self.frames)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Vignetting:
        try:
            return Vignetting(centre=(float(d["centre"][0]), float(d["centre"][1])),
                              radii=tuple(float(v) for v in d["radii_px"]),
                              gain=tuple(float(v) for v in d["gain"]),
                              frames=int(d.get("frames", 0)))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise InvalidCase(f"invalid vignetting {d!r}: {e}") from None


def crop_fits(crop: tuple[int, int, int, int], width: int, height: int) -> bool:
    """Whether a frame of ``width`` x ``height`` px holds ``crop`` (x, y, w, h px)."""
    x, y, w, h = crop
    return x + w <= width and y + h <= height


@dataclass(frozen=True)
class ScopeOptics:
    """What is known of a scope's optics (the ``"optics"`` block of camera.json)."""

    crop: tuple[int, int, int, int] | None = None
    fov: FieldOfView | None = None
    vignetting: Vignetting | None = None
    not_estimated: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.crop is not None:
            x, y, w, h = self.crop
            if x < 0 or y < 0 or w <= 0 or h <= 0:
                raise InvalidCase(f"crop {list(self.crop)} must be [x >= 0, y >= 0, "
                                  f"width > 0, height > 0]")

    def cropped(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The scope's view of a recorded frame (the frame itself without a crop).
        Raises BadFrame when the crop does not fit in the frame."""
        if self.crop is None:
            return frame
        x, y, w, h = self.crop
        if not crop_fits(self.crop, frame.shape[1], frame.shape[0]):
            raise BadFrame(f"crop {list(self.crop)} does not fit in a {frame.shape[1]}x"
                           f"{frame.shape[0]} px frame")
        return np.ascontiguousarray(frame[y:y + h, x:x + w])

    def fov_mask(self, width: int, height: int) -> NDArray[np.bool_]:
        """(height, width) bool, True inside the field of view (all True when unknown)."""
        return (self.fov or FieldOfView()).mask(width, height)

    def fov_radius(self, width: int, height: int, centre: tuple[float, float]) -> float:
        """The radius (px) of the largest circle about ``centre`` (x, y, frame px,
        corner origin) that lies inside both the field of view and the frame of
        (``width``, ``height``); 0 when ``centre`` is outside."""
        inside = np.pad(self.fov_mask(width, height).astype(np.uint8), 1)  # frame edge
        dist = cv2.distanceTransform(inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        j = int(np.clip(np.floor(centre[0]), 0, width - 1)) + 1
        i = int(np.clip(np.floor(centre[1]), 0, height - 1)) + 1
        return float(dist[i, j])

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        if self.crop is not None:
            d["crop"] = [int(v) for v in self.crop]
        if self.fov is not None:
            d["fov"] = self.fov.to_dict()
        if self.vignetting is not None:
            d["vignetting"] = self.vignetting.to_dict()
        if self.not_estimated:
            d["not_estimated"] = dict(self.not_estimated)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any], base_dir: Path | None = None) -> ScopeOptics:
        if not isinstance(d, dict):
            raise InvalidCase(f"optics must be an object, got {type(d).__name__}")
        unknown = set(d) - {"crop", "fov", "vignetting", "not_estimated"}
        if unknown:
            raise InvalidCase(f"unknown optics fields {sorted(unknown)} (crop, fov, "
                              f"vignetting, not_estimated)")
        crop = d.get("crop")
        if crop is not None:
            if not isinstance(crop, list) or len(crop) != 4:
                raise InvalidCase(f"crop must be [x, y, width, height], got {crop!r}")
            crop = tuple(int(v) for v in crop)
        return ScopeOptics(
            crop=crop,
            fov=FieldOfView.from_dict(d["fov"], base_dir) if "fov" in d else None,
            vignetting=Vignetting.from_dict(d["vignetting"]) if "vignetting" in d else None,
            not_estimated={str(k): str(v) for k, v in d.get("not_estimated", {}).items()})


# -- camera.json ------------------------------------------------------------------------


def read_optics(path: str | Path) -> ScopeOptics:
    """The ``"optics"`` block of a camera.json (empty optics when it has none).

    The file needs no camera matrix for this: ``breathvl camera fov`` can write the
    block alone. Raises InvalidCase for a missing or malformed file."""
    p = Path(path)
    if not p.is_file():
        raise InvalidCase(f"{p} does not exist")
    try:
        d = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise InvalidCase(f"{p}: not JSON: {e}") from None
    if not isinstance(d, dict):
        raise InvalidCase(f"{p}: a camera description is a JSON object")
    try:
        return ScopeOptics.from_dict(d.get("optics", {}), base_dir=p.parent)
    except InvalidCase as e:
        raise InvalidCase(f"{p}: {e}") from None


def write_optics(path: str | Path, optics: ScopeOptics, base: str | Path | None = None
                 ) -> None:
    """Write ``optics`` as the ``"optics"`` block of ``path``, keeping the rest of the
    camera description of ``base`` (default ``path`` itself when it exists)."""
    p = Path(path)
    src = Path(base) if base is not None else p
    d: dict[str, Any] = {}
    if src.is_file():
        try:
            d = json.loads(src.read_text())
        except ValueError as e:
            raise InvalidCase(f"{src}: not JSON: {e}") from None
        if not isinstance(d, dict):
            raise InvalidCase(f"{src}: a camera description is a JSON object")
    d["optics"] = optics.to_dict()
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(d, indent=2) + "\n")


def flat_field(channel: NDArray[np.uint8], gain: NDArray[np.float32]) -> NDArray[np.uint8]:
    """A uint8 image divided by a vignetting gain map of its size (clipped to 255)."""
    if channel.shape != gain.shape:
        raise BadFrame(f"image {channel.shape} and gain map {gain.shape} differ in size")
    return np.asarray(np.clip(channel.astype(np.float32) / gain, 0, 255), np.uint8)
