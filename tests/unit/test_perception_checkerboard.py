"""A real scope's K from checkerboard views (``breathvl camera calibrate
--checkerboard``), on views rendered here with a known camera: the board's plane is
seen through the camera's distortion (each output pixel undistorted with OpenCV's
``undistortPoints`` and cast onto the board by its homography, 3x3 supersampled),
so the K to recover is the one the views were made with, not one OpenCV estimated.
Also: merging into an existing camera.json (``--into``), and one-line errors for a
camera.json that holds only the optics block."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.cli import main as breathvl_main
from breathvl.errors import InvalidCase
from breathvl.geometry import Intrinsics
from breathvl.io.case import read_scope
from breathvl.io.optics import FieldOfView, ScopeOptics, read_optics, write_optics
from breathvl.io.video import write_video
from breathvl.perception.checkerboard import calibrate_checkerboard, parse_board

TRUE_K = Intrinsics(fx=190.0, fy=186.0, cx=118.5, cy=123.0, width=240, height=240,
                    distortion=(-0.22, 0.04, 0.001, -0.0015, 0.0))
"""The camera the views are rendered with (corner-origin pixels, a scope's barrel
distortion)."""
BOARD = (7, 5)  # inner corners
SQUARE_MM = 4.0
SUPERSAMPLE = 3


def render_board(k: Intrinsics, rotation: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the board (centred at its frame's origin, in its z = 0
    plane, a white border one square wide, on grey) seen by camera ``k`` with the
    board-to-camera pose (``rotation``, ``t`` mm)."""
    k_cv = k.K - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])  # OpenCV: centres at ints
    w, h = k.width * SUPERSAMPLE, k.height * SUPERSAMPLE
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    samples = np.stack([(xx.ravel() + 0.5) / SUPERSAMPLE - 0.5,
                        (yy.ravel() + 0.5) / SUPERSAMPLE - 0.5], axis=1)
    rays = cv2.undistortPoints(samples[:, None, :], k_cv, np.asarray(k.distortion))
    rays = rays.reshape(-1, 2)
    homography = np.column_stack([rotation[:, 0], rotation[:, 1], t])  # board (X, Y, 1)
    q = np.linalg.solve(homography, np.column_stack([rays, np.ones(len(rays))]).T)
    cols, rows = BOARD
    u = q[0] / q[2] / SQUARE_MM + (cols - 1) / 2 + 1  # square units from the board's edge
    v = q[1] / q[2] / SQUARE_MM + (rows - 1) / 2 + 1
    on_board = (u >= 0) & (u < cols + 1) & (v >= 0) & (v < rows + 1)
    with_border = (u >= -1) & (u < cols + 2) & (v >= -1) & (v < rows + 2)
    value = np.full(len(u), 90.0)
    value[with_border] = 235.0
    value[on_board & ((np.floor(u).astype(int) + np.floor(v).astype(int)) % 2 == 0)] = 25.0
    grey = cv2.resize(value.reshape(h, w), (k.width, k.height), interpolation=cv2.INTER_AREA)
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def board_views(n: int = 12, seed: int = 7) -> list[np.ndarray]:
    """``n`` views: tilts up to 30 degrees, 42-60 mm away, off-centre up to 10 mm."""
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(n):
        rot = Rotation.from_euler("xyz", [*rng.uniform(-30, 30, 2), rng.uniform(-20, 20)],
                                  degrees=True).as_matrix()
        t = np.array([*rng.uniform(-10, 10, 2), rng.uniform(42, 60)])
        views.append(render_board(TRUE_K, rot, t))
    return views


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    return board_views()


def assert_near_true_k(k: Intrinsics) -> None:
    assert k.width == TRUE_K.width and k.height == TRUE_K.height
    assert k.fx == pytest.approx(TRUE_K.fx, rel=0.02)
    assert k.fy == pytest.approx(TRUE_K.fy, rel=0.02)
    assert k.cx == pytest.approx(TRUE_K.cx, abs=2.0)
    assert k.cy == pytest.approx(TRUE_K.cy, abs=2.0)
    assert k.distortion[0] == pytest.approx(TRUE_K.distortion[0], abs=0.05)  # k1: barrel


def test_checkerboard_views_of_a_known_camera_give_back_its_k(views: list[np.ndarray]) -> None:
    cal = calibrate_checkerboard(views, BOARD)
    assert (cal.views_total, cal.views_found, cal.views_used) == (12, 12, 12)
    assert cal.rms_px < 0.3
    assert_near_true_k(cal.intrinsics)


def test_too_few_views_with_the_board_are_refused_naming_the_board(
        views: list[np.ndarray]) -> None:
    blank = [np.full_like(views[0], 128)] * 5
    with pytest.raises(InvalidCase, match=r"7x5 board \(inner corners\) was found whole in "
                                          r"3 of 8 views; calibration needs at least 4"):
        calibrate_checkerboard(views[:3] + blank, BOARD)
    with pytest.raises(InvalidCase, match="every view must be of one size"):
        calibrate_checkerboard([views[0], views[1][:200]], BOARD)


def test_boards_parse_as_inner_corners() -> None:
    assert parse_board("9x6") == (9, 6) and parse_board("7X5") == (7, 5)
    for bad in ("9", "9x", "2x6", "axb"):
        with pytest.raises(ValueError, match="COLSxROWS|at least 3x3"):
            parse_board(bad)


def optics_only_camera(path: Path) -> Path:
    """What `breathvl camera calibrate --video V --out camera.json` writes into a new
    file: the optics block alone."""
    write_optics(path, ScopeOptics(fov=FieldOfView("circle", circle=(120.0, 120.0, 115.0))))
    return path


def test_an_optics_only_camera_json_is_one_line_naming_the_fix(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cam = optics_only_camera(tmp_path / "camera.json")
    with pytest.raises(InvalidCase) as e:
        read_scope(cam)
    assert "\n" not in str(e.value)
    assert "holds only a scope's optics block (no K, width, height, fps)" in str(e.value)
    assert "--checkerboard" in str(e.value) and "--into camera.json" in str(e.value)
    assert breathvl_main(["track", "--case", str(tmp_path), "--method", "fam", "--out",
                          str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("breathvl: error: ")
    assert "holds only a scope's optics block" in err


def test_a_bad_camera_json_is_one_line_listing_its_problems(tmp_path: Path) -> None:
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"K": [[100, 0, 50], [0, 100, 50]], "width": 0, "fps": 10}))
    with pytest.raises(InvalidCase) as e:
        read_scope(cam)
    assert str(e.value) == (
        f"{cam}: invalid camera description: missing height; K: List should have at "
        "least 3 items after validation, not 2; width: Input should be greater than 0")


def test_calibrate_checkerboard_into_an_optics_only_camera_json(
        tmp_path: Path, views: list[np.ndarray], capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "board"
    folder.mkdir()
    for i, view in enumerate(views):
        cv2.imwrite(str(folder / f"view{i:02d}.png"), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
    cam = optics_only_camera(tmp_path / "camera.json")
    before = read_optics(cam)
    assert breathvl_main(["camera", "calibrate", "--checkerboard", str(folder), "--board",
                          "7x5", "--fps", "30", "--into", str(cam)]) == 0
    assert "from 12 checkerboard views (12 of 12 with the board)" in capsys.readouterr().out
    k, fps, optics = read_scope(cam)  # what breathvl track and breathvl-client read
    assert fps == 30.0 and optics == before  # the optics block is kept
    assert_near_true_k(k)


def test_calibrate_checkerboard_from_a_side_by_side_video_with_its_crop(
        tmp_path: Path, views: list[np.ndarray]) -> None:
    video = tmp_path / "board.mp4"
    frames = [np.hstack([v, np.full_like(v, 60)]) for v in views for _ in range(2)]
    write_video(video, frames, 25.0, 2 * TRUE_K.width, TRUE_K.height)
    cam = tmp_path / "new" / "camera.json"
    assert breathvl_main(["camera", "calibrate", "--checkerboard", str(video), "--board",
                          "7x5", "--crop", f"0,0,{TRUE_K.width},{TRUE_K.height}",
                          "--out", str(cam)]) == 0
    k, fps, optics = read_scope(cam)
    assert fps == 25.0  # the video's
    assert optics is not None and optics.crop == (0, 0, TRUE_K.width, TRUE_K.height)
    assert_near_true_k(k)


def test_calibrate_needs_a_source_and_into_an_existing_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert breathvl_main(["camera", "calibrate", "--out", str(tmp_path / "c.json")]) == 2
    assert "needs --checkerboard (K, distortion), --video" in capsys.readouterr().err
    assert breathvl_main(["camera", "calibrate", "--video", "v.mp4", "--into",
                          str(tmp_path / "none.json")]) == 2
    assert f"--into {tmp_path / 'none.json'}: no such camera.json" in capsys.readouterr().err
