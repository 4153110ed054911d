"""The client reads camera.json on its own (breathvl_client.scope, no library): the
camera and optics it sends are those the library reads from the same file and the
services convert (byte for byte), and what is wrong is one line naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from breathvl.geometry import Intrinsics
from breathvl.io.case import read_scope as library_read_scope
from breathvl.io.case import write_camera
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting, read_optics, write_optics
from breathvl_client.errors import UsageError
from breathvl_client.scope import fov_mask_file, read_scope
from services.common import wire

K = Intrinsics(fx=20.0, fy=21.5, cx=10.0, cy=8.25, width=20, height=16,
               distortion=(-0.1, 0.01, 0.0, 0.001, 0.0))


def _camera(tmp_path: Path, optics: ScopeOptics | None = None) -> Path:
    cam = tmp_path / "camera.json"
    write_camera(cam, K, fps=12.5)
    if optics is not None:
        write_optics(cam, optics)
    return cam


def _mask(tmp_path: Path) -> Path:
    img = np.zeros((16, 20), np.uint8)
    img[2:14, 3:18] = 7  # not 255: sent as 255 inside, as the library does
    cv2.imwrite(str(tmp_path / "mask.png"), img)
    return tmp_path / "mask.png"


@pytest.mark.parametrize("optics", [
    None,
    ScopeOptics(crop=(4, 2, 20, 16), fov=FieldOfView("circle", circle=(10, 8, 7.5)),
                vignetting=Vignetting((10.0, 8.0), (0.0, 4.0, 9.5), (1.0, 0.8, 0.5), 12),
                not_estimated={"vignetting": "too few frames"}),
    ScopeOptics(fov=FieldOfView("polygon", points=((1, 1), (19, 2), (10, 15)))),
    ScopeOptics(fov=FieldOfView("full")),
    "mask",
])
def test_the_client_sends_what_the_library_reads(tmp_path: Path,
                                                 optics: ScopeOptics | str | None) -> None:
    if optics == "mask":
        optics = ScopeOptics(fov=FieldOfView("mask", mask_file=_mask(tmp_path)))
    assert not isinstance(optics, str)
    cam = _camera(tmp_path, optics)
    k, fps, lib_optics = library_read_scope(cam)
    got = read_scope(cam)
    assert got.fps == fps
    assert wire.intrinsics_to_proto(k).SerializeToString() == \
        wire.intrinsics_to_proto(got.camera).SerializeToString()
    if lib_optics is None:
        assert got.optics is None and got.crop is None
        return
    want = wire.optics_to_proto(lib_optics, k.width, k.height)
    assert got.optics is not None
    assert got.optics.SerializeToString(deterministic=True) == \
        want.SerializeToString(deterministic=True)
    assert got.crop == lib_optics.crop


def test_an_optics_only_camera_json_is_refused_as_the_library_refuses_it(tmp_path: Path
                                                                        ) -> None:
    from breathvl.errors import InvalidCase

    cam = tmp_path / "camera.json"
    write_optics(cam, ScopeOptics(fov=FieldOfView("full")))
    with pytest.raises(InvalidCase) as want:
        library_read_scope(cam)
    with pytest.raises(UsageError) as got:
        read_scope(cam)
    assert str(got.value) == str(want.value)


def test_the_mask_file_of_an_optics_only_camera_json_is_found(tmp_path: Path) -> None:
    cam = tmp_path / "camera.json"
    write_optics(cam, ScopeOptics(fov=FieldOfView("mask", mask_file=Path("fov.png"))))
    assert fov_mask_file(cam) == tmp_path / "fov.png"
    fov = read_optics(cam).fov
    assert fov is not None and fov_mask_file(cam) == fov.mask_file
    write_optics(cam, ScopeOptics(fov=FieldOfView("circle", circle=(1, 1, 1))))
    assert fov_mask_file(cam) is None


@pytest.mark.parametrize("change,message", [
    (lambda d: d.pop("K"), "invalid camera description: missing K"),
    (lambda d: d.update(fps=0), "fps must be positive"),
    (lambda d: d.update(width=12.5), "width must be a whole number"),
    (lambda d: d.update(distortion=[0.1]), "distortion needs 5 coefficients"),
    (lambda d: d.update(optics={"crop": [0, 0, 10, 16]}), "the crop is 10x16 px but the camera"),
    (lambda d: d.update(optics={"fov": {"kind": "polygon", "points": [[0, 0], [1, 1]]}}),
     "needs at least 3 points"),
    (lambda d: d.update(optics={"fov": {"kind": "mask", "file": "nope.png"}}),
     "nope.png is missing or not an image"),
    (lambda d: d.update(optics={"tint": 1}), "unknown optics fields ['tint']"),
])
def test_a_bad_camera_json_is_one_line_naming_the_field(tmp_path: Path, change, message: str
                                                        ) -> None:
    cam = _camera(tmp_path)
    d = json.loads(cam.read_text())
    change(d)
    cam.write_text(json.dumps(d))
    with pytest.raises(UsageError) as e:
        read_scope(cam)
    assert message in str(e.value) and "\n" not in str(e.value)
