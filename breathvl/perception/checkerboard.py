"""A scope's camera matrix and lens distortion from views of a printed checkerboard
(``breathvl camera calibrate --checkerboard``): OpenCV's ``findChessboardCorners``
and ``cornerSubPix`` in each view, then ``calibrateCamera`` (Zhang's method, the
5-coefficient distortion model k1 k2 p1 p2 k3).

The views are a folder of images or a video of the board held before the scope at
several distances and tilts, filling different parts of the image. Pixels are those
of the scope's view (the optics' crop applied first); the result is an
:class:`~breathvl.geometry.Intrinsics` in the library's corner-origin pixels (OpenCV
puts pixel centres at integers: its principal point moves by half a pixel).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.geometry import Intrinsics
from breathvl.io.optics import ScopeOptics
from breathvl.io.video import read_frames

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
"""The image files a folder of views is read from (case-insensitive)."""
MIN_VIEWS = 4
"""Views with the whole board found that calibration needs at least."""
MAX_VIEWS = 40
"""Views used at most (evenly spaced over those found): more add time, not accuracy."""


@dataclass(frozen=True)
class CheckerboardCalibration:
    """What :func:`calibrate_checkerboard` found.

    Attributes:
        intrinsics: K (corner-origin px), image size and distortion of the views.
        rms_px: root-mean-square reprojection error over every corner used, px.
        views_used: views calibrated on; views_found: views with the whole board
            found; views_total: views looked at.
    """

    intrinsics: Intrinsics
    rms_px: float
    views_used: int
    views_found: int
    views_total: int

    def to_dict(self) -> dict[str, object]:
        return {**self.intrinsics.to_dict(), "rms_px": self.rms_px,
                "views_used": self.views_used, "views_found": self.views_found,
                "views_total": self.views_total}


def parse_board(text: str) -> tuple[int, int]:
    """``COLSxROWS`` (inner corners, e.g. ``9x6``) as (cols, rows); ValueError else."""
    cols, sep, rows = text.lower().partition("x")
    if not sep or not cols.strip().isdigit() or not rows.strip().isdigit():
        raise ValueError(f"a board is COLSxROWS inner corners (e.g. 9x6), got {text!r}")
    c, r = int(cols), int(rows)
    if c < 3 or r < 3:
        raise ValueError(f"a board needs at least 3x3 inner corners, got {text!r}")
    return c, r


def checkerboard_views(source: str | Path, optics: ScopeOptics | None = None,
                       every: int = 1) -> Iterator[NDArray[np.uint8]]:
    """The views of ``source`` (a folder of images, sorted by name, or a video: every
    ``every``-th frame) as (H, W, 3) uint8 RGB, cut to the optics' crop (a view that
    already has the crop's size is taken as cut). Raises InvalidCase for a source
    that is not there or holds no image."""
    p = Path(source)
    crop = optics.crop if optics is not None else None

    def cut(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        if crop is None or image.shape[1::-1] == crop[2:] or optics is None:
            return image
        return optics.cropped(image)

    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InvalidCase(f"{p} holds no image ({', '.join(IMAGE_SUFFIXES)})")
        for f in files[::every]:
            bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InvalidCase(f"{f} cannot be read as an image")
            yield cut(np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8))
        return
    if not p.exists():
        raise InvalidCase(f"{p} does not exist (a folder of checkerboard images or a video)")
    for i, frame in enumerate(read_frames(p)):
        if i % every == 0:
            yield cut(frame)


def find_board(image: NDArray[np.uint8], board: tuple[int, int]
               ) -> NDArray[np.float32] | None:
    """The board's inner corners in ``image`` ((cols·rows, 1, 2) float32, OpenCV's
    pixel-centre coordinates, refined to sub-pixel), None when the whole board is not
    found."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    found, corners = cv2.findChessboardCorners(
        gray, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return np.asarray(cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria),
                      dtype=np.float32)


def calibrate_checkerboard(views: Iterable[NDArray[np.uint8]], board: tuple[int, int],
                           max_views: int = MAX_VIEWS) -> CheckerboardCalibration:
    """K and distortion from ``views`` of a checkerboard with ``board`` = (cols, rows)
    inner corners (the square size does not enter K). Raises InvalidCase when the
    views differ in size or fewer than :data:`MIN_VIEWS` show the whole board."""
    size: tuple[int, int] | None = None
    found: list[NDArray[np.float32]] = []
    total = 0
    for image in views:
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise InvalidCase(f"checkerboard view {total} is {w}x{h} px, the first "
                              f"{size[0]}x{size[1]}: every view must be of one size")
        total += 1
        corners = find_board(image, board)
        if corners is not None:
            found.append(corners)
    if size is None:
        raise InvalidCase("no checkerboard view to calibrate on")
    if len(found) < MIN_VIEWS:
        raise InvalidCase(
            f"the {board[0]}x{board[1]} board (inner corners) was found whole in "
            f"{len(found)} of {total} views; calibration needs at least {MIN_VIEWS}: "
            f"check --board (inner corners, not squares) and that the whole board with a "
            f"white border is in view, sharp and not over-exposed")
    pick = np.unique(np.linspace(0, len(found) - 1, min(max_views, len(found))).round()
                     .astype(int))
    grid = np.zeros((board[0] * board[1], 3), np.float32)
    grid[:, :2] = np.mgrid[0:board[0], 0:board[1]].T.reshape(-1, 2)
    rms, k_cv, dist, _, _ = cv2.calibrateCamera(
        [grid] * len(pick), [found[i] for i in pick], size, None, None)
    d = [float(v) for v in np.asarray(dist, dtype=np.float64).ravel()] + [0.0] * 5
    k = np.asarray(k_cv, dtype=np.float64)
    intrinsics = Intrinsics(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]) + 0.5,
                            cy=float(k[1, 2]) + 0.5, width=size[0], height=size[1],
                            distortion=(d[0], d[1], d[2], d[3], d[4]))
    return CheckerboardCalibration(intrinsics, float(rms), len(pick), len(found), total)
