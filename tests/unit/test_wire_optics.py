"""A real scope's optics on the wire (``ScopeOptics`` in common.proto, services.common.wire):
each kind of field of view and the vignetting round trip, every malformed field is
refused by name, and a recorded frame is cropped (and reduced) on decoding as the
library crops it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from breathvl.errors import BadFrame
from breathvl.io.case import read_scope, write_scope
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting
from breathvl.perception.working import reduce_frame
from breathvl_wire.v1 import common_pb2 as pb
from breathvl_wire.v1 import tracking_pb2
from services.common import wire
from tests.protos import camera_proto

W, H = 40, 30
VIGNETTING = Vignetting(centre=(20.0, 15.5), radii=(0.0, 10.0, 25.0), gain=(1.0, 0.8, 0.45),
                        frames=12)


def disc(w: int = W, h: int = H) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.hypot(xx + 0.5 - w / 2, yy + 0.5 - h / 2) <= 12


@pytest.mark.parametrize("fov", [
    None, FieldOfView(), FieldOfView("circle", circle=(20.25, 15.0, 12.5)),
    FieldOfView("polygon", points=((2.0, 2.0), (38.0, 2.0), (30.5, 28.0))),
])
def test_optics_round_trip(fov: FieldOfView | None) -> None:
    optics = ScopeOptics(crop=(7, 3, W, H), fov=fov, vignetting=VIGNETTING,
                         not_estimated={"response": "no phantom of known geometry"})
    msg = wire.optics_to_proto(optics, W, H)
    back = wire.optics_from_proto(pb.ScopeOptics.FromString(msg.SerializeToString()), W, H)
    assert back == optics


def test_empty_optics_round_trip_and_stay_set() -> None:
    msg = wire.optics_to_proto(ScopeOptics(), W, H)
    open_msg = tracking_pb2.OpenSession(optics=msg)
    assert open_msg.HasField("optics")  # set, though every field in it is unknown
    assert wire.optics_from_proto(open_msg.optics, W, H) == ScopeOptics()


def test_a_mask_file_goes_as_png_and_comes_back_the_same_mask(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "m.png"), np.where(disc(), 200, 0).astype(np.uint8))
    fov = FieldOfView("mask", mask_file=tmp_path / "m.png")
    msg = wire.fov_to_proto(fov, W, H)
    assert msg.kind == "mask" and msg.mask_png.startswith(b"\x89PNG")
    back = wire.fov_from_proto(msg, W, H)
    assert isinstance(back, wire.InlineFovMask)
    np.testing.assert_array_equal(back.mask(W, H), disc())
    # an inline mask goes as its own bytes; written beside a camera.json it is a file
    assert wire.fov_to_proto(back, W, H).mask_png == msg.mask_png
    k = wire.intrinsics_from_proto(camera_proto(width=W, height=H, cx=20, cy=15, fx=30,
                                                fy=30))
    (tmp_path / "out").mkdir()
    write_scope(tmp_path / "out" / "camera.json", k, 15.0, ScopeOptics(fov=back))
    _, _, optics = read_scope(tmp_path / "out" / "camera.json")
    assert optics is not None and optics.fov is not None and optics.fov.kind == "mask"
    assert optics.fov.mask_file == tmp_path / "out" / "fov.png"
    np.testing.assert_array_equal(optics.fov_mask(W, H), disc())


def _msg(**fields: object) -> pb.ScopeOptics:
    return pb.ScopeOptics(**fields)  # type: ignore[arg-type]


def _png(mask: np.ndarray) -> bytes:
    return wire.mask_to_png(mask)


@pytest.mark.parametrize("msg, words", [
    (_msg(crop=pb.PixelRect(x=0, y=0, width=W, height=H + 1)),
     f"optics.crop: the crop is {W}x{H + 1} px but the camera {W}x{H}"),
    (_msg(crop=pb.PixelRect(x=70000, y=70000, width=W, height=H)),
     "optics.crop: [70000, 70000, 40, 30] lies outside the largest frame"),
    (_msg(fov=pb.FieldOfView(kind="oval")),
     "optics.fov.kind must be one of full, circle, polygon, mask, got 'oval'"),
    (_msg(fov=pb.FieldOfView(kind="circle")),
     "optics.fov.circle: a circular field of view needs cx, cy and r"),
    (_msg(fov=pb.FieldOfView(kind="circle", circle=pb.FovCircle(cx=20, cy=15, r=0))),
     "optics.fov.circle: the radius r must be > 0 px"),
    (_msg(fov=pb.FieldOfView(kind="circle", circle=pb.FovCircle(cx=100, cy=15, r=5))),
     "optics.fov.circle: the circle (100, 15, r 5) lies outside the 40x30 px frame"),
    (_msg(fov=pb.FieldOfView(kind="circle", circle=pb.FovCircle(cx=float("nan"), cy=1,
                                                                 r=5))),
     "optics.fov.circle must be finite numbers"),
    (_msg(fov=pb.FieldOfView(kind="polygon", points=[pb.Vec2(x=1, y=1), pb.Vec2(x=5, y=1)])),
     "optics.fov.points: a polygonal field of view needs 3 to 4096 points, got 2"),
    (_msg(fov=pb.FieldOfView(kind="polygon", points=[
        pb.Vec2(x=-9, y=-9), pb.Vec2(x=-5, y=-9), pb.Vec2(x=-5, y=-2)])),
     "optics.fov.points: the polygon lies outside the 40x30 px frame"),
    (_msg(fov=pb.FieldOfView(kind="full", circle=pb.FovCircle(cx=1, cy=1, r=1))),
     "optics.fov: circle set for a field of view of kind 'full'"),
    (_msg(fov=pb.FieldOfView(kind="mask")),
     "optics.fov.mask_png: a mask field of view needs the mask's PNG bytes"),
    (_msg(fov=pb.FieldOfView(kind="mask", mask_png=b"\xff\xd8 a jpeg?")),
     "optics.fov.mask_png: the field-of-view mask is not a decodable PNG image"),
    (_msg(fov=pb.FieldOfView(kind="mask", mask_png=_png(disc(W, H - 1)))),
     "optics.fov.mask_png: the field-of-view mask is 40x29 px, the frame 40x30"),
    (_msg(fov=pb.FieldOfView(kind="mask", mask_png=_png(np.zeros((H, W), bool)))),
     "optics.fov.mask_png: the mask has no pixel inside"),
    (_msg(vignetting=pb.Vignetting(radii_px=[0, 1], gain=[1, 0.5])),
     "optics.vignetting.centre: the profile needs its centre"),
    (_msg(vignetting=pb.Vignetting(centre=pb.Vec2(), radii_px=[0, 1, 2], gain=[1, 0.5])),
     "optics.vignetting.gain: one gain per radius: 2 gains for 3 radii"),
    (_msg(vignetting=pb.Vignetting(centre=pb.Vec2(), radii_px=[0], gain=[1])),
     "optics.vignetting.radii_px: 2 to 4096 radii, got 1"),
    (_msg(vignetting=pb.Vignetting(centre=pb.Vec2(), radii_px=[0, 5, 5], gain=[1, .9, .8])),
     "optics.vignetting.radii_px: the radii must increase"),
    (_msg(vignetting=pb.Vignetting(centre=pb.Vec2(), radii_px=[0, 5], gain=[1, 1.5])),
     r"optics.vignetting.gain: every gain must be in (0, 1]"),
    (_msg(vignetting=pb.Vignetting(centre=pb.Vec2(), radii_px=[0, 5], gain=[1, float("nan")])),
     r"optics.vignetting.gain: every gain must be in (0, 1]"),
])
def test_malformed_optics_are_refused_naming_the_field(msg: pb.ScopeOptics, words: str) -> None:
    with pytest.raises(ValueError) as err:
        wire.optics_from_proto(msg, W, H)
    assert words in str(err.value)


def _recorded(seed: int = 0) -> np.ndarray:
    """A 64x48 side-by-side recording; the scope's view is its 40x30 px at (8, 4)."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)


@pytest.mark.parametrize("fmt", ["raw", "png"])
@pytest.mark.parametrize("factor", [1, 2])
def test_a_recorded_frame_is_cropped_as_the_library_crops_it(fmt: str, factor: int) -> None:
    frame = _recorded()
    optics = ScopeOptics(crop=(8, 4, W, H))
    got = wire.decode_image_cropped(wire.encode_image(frame, fmt), (8, 4, W, H), factor)
    expected = reduce_frame(optics.cropped(frame), factor)
    np.testing.assert_array_equal(got, expected)
    msg = tracking_pb2.Frame(image=wire.encode_image(frame, fmt), index=3, timestamp=0.2)
    img, index, t = wire.frame_from_proto(msg, W, H, factor, crop=(8, 4, W, H))
    np.testing.assert_array_equal(img, expected)
    assert (index, t) == (3, 0.2)


@pytest.mark.parametrize("x", [8, 7])  # on the reduced grid (scaled JPEG decoding) or not
def test_a_jpeg_frame_is_cropped_and_reduced_close_to_the_full_decoding(x: int) -> None:
    smooth = cv2.GaussianBlur(_recorded(), (0, 0), 3)
    image = wire.encode_image(smooth, "jpeg", 95)
    got = wire.decode_image_cropped(image, (x, 4, W, H), 2)
    full = wire.decode_image(image)
    expected = reduce_frame(np.ascontiguousarray(full[4:4 + H, x:x + W]), 2)
    assert got.shape == (H // 2, W // 2, 3)
    assert np.abs(got.astype(int) - expected.astype(int)).mean() < 3.0


def test_a_frame_that_does_not_contain_the_crop_is_a_bad_frame() -> None:
    small = np.zeros((30, 45, 3), np.uint8)  # wide enough, one row short of y + height
    for fmt in ("raw", "png", "jpeg"):
        with pytest.raises(BadFrame, match=r"frame is 45x30 px: it does not contain the "
                                           r"optics' crop \[5, 1, 40, 30\]"):
            wire.decode_image_cropped(wire.encode_image(small, fmt), (5, 1, W, H), 2)
    with pytest.raises(BadFrame, match="no image data"):
        wire.decode_image_cropped(pb.Image(), (0, 0, W, H))
