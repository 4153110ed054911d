"""A real scope's optics: field of view and vignetting estimated from synthetic videos
whose truth is known, camera.json's optics block, the lumen detector with optics, and
`breathvl camera` / `breathvl perceive` on a small video."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from breathvl.cli import main as breathvl_main
from breathvl.errors import BadFrame, InvalidCase
from breathvl.io.case import read_camera
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting, read_optics, write_optics
from breathvl.io.video import write_video
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.optics import estimate_fov, estimate_vignetting
from breathvl.perception.perceive import leaf_lumens, perceive_video

W = H = 160
WALL_RED = 220


def radial_gain(w: int, h: int, corner: float) -> np.ndarray:
    """1 at the centre, ``corner`` at the frame corners, quadratic in the radius."""
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx + 0.5 - w / 2, yy + 0.5 - h / 2) / np.hypot(w / 2, h / 2)
    return (1.0 - (1.0 - corner) * r**2).astype(np.float32)


def scope_frames(n: int, fov: np.ndarray | None = None, corner: float = 1.0,
                 seed: int = 0) -> list[np.ndarray]:
    """A textured wall (red WALL_RED) with one dark lumen that moves, vignetted by
    ``corner`` and black outside ``fov``."""
    rng = np.random.default_rng(seed)
    gain = radial_gain(W, H, corner)
    out = []
    for i in range(n):
        img = np.empty((H, W, 3), np.float32)
        img[...] = (WALL_RED, 140, 130)
        img += rng.normal(0, 4, img.shape)
        cx, cy = 80 + 40 * np.cos(i * 0.7), 80 + 40 * np.sin(i * 1.1)
        cv2.circle(img, (int(cx), int(cy)), 14, (30, 20, 20), -1)
        img *= gain[..., None]
        if fov is not None:
            img[~fov] = rng.uniform(0, 6, (int((~fov).sum()), 3))
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


# -- field of view --------------------------------------------------------------------


def test_field_of_view_masks() -> None:
    assert FieldOfView().mask(4, 3).all()
    disc = FieldOfView("circle", circle=(5.0, 5.0, 3.0)).mask(10, 10)
    assert disc[5, 5] and not disc[0, 0] and disc.sum() == pytest.approx(np.pi * 9, rel=0.2)
    square = FieldOfView("polygon", points=((2, 2), (8, 2), (8, 8), (2, 8))).mask(10, 10)
    assert square[5, 5] and not square[0, 9]


def test_mask_file_must_exist_and_fit(tmp_path: Path) -> None:
    m = np.zeros((10, 12), np.uint8)
    m[2:8, 2:10] = 255
    cv2.imwrite(str(tmp_path / "fov.png"), m)
    fov = FieldOfView.from_dict({"kind": "mask", "file": "fov.png"}, base_dir=tmp_path)
    assert fov.mask(12, 10).sum() == 48
    with pytest.raises(InvalidCase, match="is 12x10 px, the frame 20x10"):
        fov.mask(20, 10)
    with pytest.raises(InvalidCase, match="missing or not an image"):
        FieldOfView.from_dict({"kind": "mask", "file": "nope.png"}, tmp_path).mask(12, 10)


def test_bad_field_of_view_descriptions_are_named() -> None:
    with pytest.raises(InvalidCase, match="unknown field-of-view kind 'oval'"):
        FieldOfView.from_dict({"kind": "oval"})
    with pytest.raises(InvalidCase, match="radius r > 0"):
        FieldOfView.from_dict({"kind": "circle", "cx": 1, "cy": 1, "r": 0})
    with pytest.raises(InvalidCase, match="at least 3 points"):
        FieldOfView.from_dict({"kind": "polygon", "points": [[0, 0], [1, 1]]})


def test_a_circular_field_of_view_is_found_as_a_circle() -> None:
    truth = FieldOfView("circle", circle=(80.0, 80.0, 70.0))
    fov, figures = estimate_fov(scope_frames(30, truth.mask(W, H)))
    assert fov.kind == "circle" and fov.circle is not None
    cx, cy, r = fov.circle
    assert (cx, cy, r) == pytest.approx((80, 80, 70), abs=3.0)
    assert figures["frames"] == 30


def test_an_octagon_is_found_as_a_polygon_that_leaves_the_corners_out() -> None:
    octagon = FieldOfView("polygon", points=((40, 5), (120, 5), (155, 40), (155, 120),
                                             (120, 155), (40, 155), (5, 120), (5, 40)))
    truth = octagon.mask(W, H)
    fov, _ = estimate_fov(scope_frames(30, truth))
    got = fov.mask(W, H)
    assert fov.kind == "polygon"
    assert (got & truth).sum() / truth.sum() > 0.97  # covers the view
    assert (got & ~truth).sum() / (~truth).sum() < 0.1  # and not the black corners
    assert not got[0, 0] and not got[-1, -1]


def test_a_video_without_black_edges_has_a_full_field_of_view() -> None:
    fov, figures = estimate_fov(scope_frames(20, corner=0.6))
    assert fov.kind == "full" and figures["inside_fraction"] == 1.0


def test_field_of_view_errors() -> None:
    with pytest.raises(InvalidCase, match="no frames"):
        estimate_fov([])
    black = [np.zeros((20, 20, 3), np.uint8)] * 5
    with pytest.raises(InvalidCase, match="dark and still everywhere"):
        estimate_fov(black)
    with pytest.raises(InvalidCase, match="frame 1 is 10x20 px"):
        estimate_fov([np.zeros((20, 20, 3), np.uint8), np.zeros((20, 10, 3), np.uint8)])


# -- vignetting -----------------------------------------------------------------------


def test_vignetting_is_recovered_from_a_video_with_moving_lumens() -> None:
    vig = estimate_vignetting(scope_frames(40, corner=0.5))
    truth = radial_gain(W, H, 0.5)
    got = vig.gain_map(W, H)
    # inside the inscribed circle and out to the corners, within 6 % of the truth
    assert np.abs(got - truth).max() < 0.06
    assert vig.gain[0] == pytest.approx(1.0) and vig.gain[-1] < 0.6
    assert all(b <= a for a, b in zip(vig.gain, vig.gain[1:], strict=False))
    assert vig.frames == 40


def test_vignetting_needs_enough_frames_and_skips_black_ones() -> None:
    with pytest.raises(InvalidCase, match="at least 10"):
        estimate_vignetting(scope_frames(5))
    frames = scope_frames(12) + [np.zeros((H, W, 3), np.uint8)] * 3
    assert estimate_vignetting(frames).frames == 12


def test_vignetting_inside_a_circular_field_is_centred_on_it() -> None:
    fov = FieldOfView("circle", circle=(80.0, 80.0, 70.0))
    vig = estimate_vignetting(scope_frames(30, fov.mask(W, H), corner=0.6), fov)
    assert vig.centre == (80.0, 80.0)
    assert vig.radii[-1] <= 71


# -- camera.json ------------------------------------------------------------------------


def optics_example() -> ScopeOptics:
    return ScopeOptics(crop=(0, 0, 160, 160),
                       fov=FieldOfView("circle", circle=(80.0, 80.0, 70.0)),
                       vignetting=Vignetting(centre=(80.0, 80.0), radii=(0.0, 70.0),
                                             gain=(1.0, 0.5), frames=12),
                       not_estimated={"response": "not estimated"})


def test_optics_round_trip_keeps_the_camera(tmp_path: Path) -> None:
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"K": [[100, 0, 80], [0, 100, 80], [0, 0, 1]],
                               "width": 160, "height": 160, "fps": 20}))
    write_optics(cam, optics_example())
    d = json.loads(cam.read_text())
    assert d["fps"] == 20 and d["K"][0][0] == 100
    assert read_optics(cam) == optics_example()


def test_tracking_refuses_a_camera_with_optics_it_would_ignore(tmp_path: Path) -> None:
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"K": [[100, 0, 80], [0, 100, 80], [0, 0, 1]],
                               "width": 160, "height": 160, "fps": 20}))
    read_camera(cam)
    write_optics(cam, optics_example())
    with pytest.raises(InvalidCase, match="carries scope optics"):
        read_camera(cam)


def test_bad_optics_blocks_are_named(tmp_path: Path) -> None:
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"optics": {"crop": [0, 0, 10]}}))
    with pytest.raises(InvalidCase, match=r"crop must be \[x, y, width, height\]"):
        read_optics(cam)
    cam.write_text(json.dumps({"optics": {"lens": 1}}))
    with pytest.raises(InvalidCase, match="unknown optics fields"):
        read_optics(cam)
    cam.write_text(json.dumps({"optics": {"vignetting": {"centre": [0, 0], "radii_px": [0, 1],
                                                         "gain": [1.0, 1.5]}}}))
    with pytest.raises(InvalidCase, match=r"gains must be in \(0, 1\]"):
        read_optics(cam)


def test_a_crop_that_does_not_fit_is_a_bad_frame() -> None:
    with pytest.raises(BadFrame, match="does not fit"):
        ScopeOptics(crop=(100, 0, 100, 100)).cropped(np.zeros((100, 150, 3), np.uint8))
    side_by_side = np.zeros((100, 200, 3), np.uint8)
    side_by_side[:, 100:] = 255
    assert ScopeOptics(crop=(0, 0, 100, 100)).cropped(side_by_side).max() == 0


# -- the lumen detector with optics ---------------------------------------------------


def test_flat_field_removes_the_corners_that_vignetting_makes_dark() -> None:
    frame = scope_frames(1, corner=0.35)[0]
    lumen_at = (80 + 40, 80)  # frame 0's lumen
    plain = leaf_lumens(LumenDetector().detect_regions(frame))
    assert len(plain) > 1  # the dark corners pass for openings
    vig = Vignetting(centre=(80.0, 80.0), radii=tuple(np.linspace(0, 114, 20)),
                     gain=tuple(1.0 - 0.65 * (np.linspace(0, 114, 20) / 113.2) ** 2), frames=1)
    det = LumenDetector(optics=ScopeOptics(vignetting=vig), optics_size=(W, H))
    (lu,) = leaf_lumens(det.detect_regions(frame))
    assert (lu.x, lu.y) == pytest.approx(lumen_at, abs=2.0)


def test_outside_the_field_of_view_is_ignored_at_any_frame_size() -> None:
    fov = FieldOfView("circle", circle=(80.0, 80.0, 66.0))
    frame = scope_frames(1, fov.mask(W, H))[0]
    assert len(LumenDetector().detect_regions(frame)) >= 1
    optics = ScopeOptics(fov=fov)
    (lu,) = leaf_lumens(LumenDetector(optics=optics, optics_size=(W, H)).detect_regions(frame))
    assert (lu.x, lu.y) == pytest.approx((120, 80), abs=2.0)
    big = cv2.resize(frame, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST)
    (lu2,) = leaf_lumens(LumenDetector(optics=optics, optics_size=(W, H)).detect_regions(big))
    assert (lu2.x, lu2.y) == pytest.approx((240, 160), abs=4.0)


def test_optics_need_their_size() -> None:
    with pytest.raises(ValueError, match="optics_size"):
        LumenDetector(optics=ScopeOptics())


# -- perceive and the camera commands -------------------------------------------------


@pytest.fixture()
def scope_video(tmp_path: Path) -> Path:
    """A 320x160 side-by-side recording: the scope's view (circular field) on the left."""
    fov = FieldOfView("circle", circle=(80.0, 80.0, 72.0)).mask(W, H)
    frames = [np.hstack([f, np.full_like(f, 90)]) for f in scope_frames(24, fov, 0.5)]
    path = tmp_path / "scope.mp4"
    write_video(path, frames, 20.0, 2 * W, H)
    return path


def test_perceive_writes_lumens_and_a_contact_sheet(tmp_path: Path, scope_video: Path) -> None:
    optics = ScopeOptics(crop=(0, 0, W, H), fov=FieldOfView("circle", circle=(80, 80, 70)))
    res = perceive_video(scope_video, tmp_path / "out", optics=optics, frames=[0, 5, 9],
                         sheet_frames=3)
    lines = [json.loads(s) for s in res.lumens_jsonl.read_text().splitlines()]
    assert [r["frame"] for r in lines] == [0, 5, 9]
    first = lines[0]["lumens"]
    assert set(first[0]) == {"x", "y", "area", "level", "track_id", "parent_id"}
    leaves = [lu for lu in first if lu["track_id"] not in {o["parent_id"] for o in first}]
    # the real-scope detector centres a lumen on its darkest part: on this flat disc
    # (radius 14) after mp4 compression, that lies up to about 6 px off its centre
    assert any(math.hypot(lu["x"] - 120.5, lu["y"] - 80.5) < 8 for lu in leaves)
    sheet = cv2.imread(str(res.contact_sheet))
    assert sheet is not None and sheet.shape[1] == 2 * 3 * 240 and sheet.std() > 10
    info = json.loads(res.summary.read_text())
    assert info["frames_processed"] == 3 and info["depth_camera"].startswith("default")


def test_perceive_names_bad_frame_indices(tmp_path: Path, scope_video: Path) -> None:
    with pytest.raises(InvalidCase, match="frame 99 is beyond the video's end"):
        perceive_video(scope_video, tmp_path / "o", frames=[1, 99])
    with pytest.raises(InvalidCase, match=">= 0"):
        perceive_video(scope_video, tmp_path / "o", frames=[-1])


def test_camera_commands_and_perceive_cli(tmp_path: Path, scope_video: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    cam = tmp_path / "camera.json"
    assert breathvl_main(["camera", "fov", "--video", str(scope_video), "--crop",
                          f"0,0,{W},{H}", "--out", str(cam)]) == 0
    optics = read_optics(cam)
    assert optics.crop == (0, 0, W, H) and optics.fov is not None
    assert optics.fov.kind == "circle"
    assert breathvl_main(["camera", "calibrate", "--video", str(scope_video), "--out",
                          str(cam)]) == 0
    optics = read_optics(cam)
    assert optics.vignetting is not None and optics.vignetting.gain[-1] < 0.9
    assert {"response", "falloff"} <= set(optics.not_estimated)
    out = tmp_path / "perceive"
    assert breathvl_main(["perceive", "--video", str(scope_video), "--camera", str(cam),
                          "--out", str(out)]) == 0
    assert len((out / "lumens.jsonl").read_text().splitlines()) == 24
    assert "contact sheet ->" in capsys.readouterr().out
    assert breathvl_main(["perceive", "--video", str(tmp_path / "none.mp4"), "--out",
                          str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_gain_map_for_frames_of_another_size_scales_each_pixel_into_the_reference() -> None:
    vig = Vignetting(centre=(80.0, 80.0), radii=(0.0, 114.0), gain=(1.0, 0.4), frames=10)
    small = vig.gain_map(W, H)
    big = vig.gain_map(2 * W, 2 * H, reference=(W, H))
    assert big.shape == (2 * H, 2 * W)
    # the four pixels of the big map over one small pixel average to it (linear in r
    # away from the centre, within the interpolation's curvature)
    pooled = big.reshape(H, 2, W, 2).mean(axis=(1, 3))
    assert np.abs(pooled - small).max() < 0.01
    assert big[H, W] == pytest.approx(1.0, abs=0.01) and big[0, 0] < 0.45


def test_a_malformed_crop_is_an_argument_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        breathvl_main(["camera", "fov", "--video", "v.mp4", "--crop", "0,0,400", "--out",
                       "c.json"])
    assert e.value.code == 2
    assert "--crop takes X,Y,WIDTH,HEIGHT px" in capsys.readouterr().err


def test_fov_radius_is_the_largest_circle_inside_the_view_and_the_frame() -> None:
    circle = ScopeOptics(fov=FieldOfView("circle", circle=(80.0, 80.0, 50.0)))
    assert circle.fov_radius(W, H, (80.0, 80.0)) == pytest.approx(50.0, abs=1.0)
    assert circle.fov_radius(W, H, (100.0, 80.0)) == pytest.approx(30.0, abs=1.0)
    assert ScopeOptics().fov_radius(W, H, (80.0, 60.0)) == pytest.approx(60.0, abs=1.0)
    assert circle.fov_radius(W, H, (5.0, 5.0)) == 0.0
