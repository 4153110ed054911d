"""A real scope's optics estimated from its own video: the field of view and the
vignetting (``breathvl camera fov`` / ``breathvl camera calibrate``).

What they estimate is the ``"optics"`` block of camera.json,
:class:`~breathvl.io.optics.ScopeOptics`. Pixels: frame pixels of the cropped
frame, origin at the top-left corner.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting
from breathvl.io.video import read_frames

#: Grey level (0-255) below which a pixel that never changes counts as outside.
FOV_DARK_LEVEL = 24
#: Grey-level standard deviation over frames below which a pixel "never moves".
FOV_STILL_STD = 4.0
#: Analysis size (longer side, px) of the estimators.
ANALYSIS_SIZE = 160
#: Number of radial bins of a vignetting profile.
VIGNETTING_BINS = 24


# -- estimation from a video ----------------------------------------------------------


def _analysis_scale(width: int, height: int) -> tuple[int, int]:
    f = max(1.0, max(width, height) / ANALYSIS_SIZE)
    return max(1, round(width / f)), max(1, round(height / f))


def estimate_fov(frames: Iterable[NDArray[np.uint8]]) -> tuple[FieldOfView, dict[str, float]]:
    """The field of view of a scope from its (cropped) video.

    Outside the field of view a pixel is dark in every frame and never changes:
    maximum grey level over the frames below ``FOV_DARK_LEVEL`` and standard
    deviation below ``FOV_STILL_STD`` (at the analysis size, ``ANALYSIS_SIZE``). The
    inside is the largest connected region of the rest, with its holes filled (a
    lumen that stays dark is inside). Result: ``full`` when the inside covers
    99.5 % of the frame or more, else a ``circle`` when the region fills 97 % of its
    enclosing circle's part in the frame, else its ``polygon`` (the convex hull),
    in frame pixels. Also returns figures: frames used, the fraction inside.

    Raises InvalidCase for no frames, frames of changing size or a video dark
    everywhere.
    """
    mx: NDArray[np.float64] | None = None
    s1: NDArray[np.float64] | None = None
    s2: NDArray[np.float64] | None = None
    n, size = 0, None
    for frame in frames:
        if size is None:
            size = frame.shape[:2]
        elif frame.shape[:2] != size:
            raise InvalidCase(f"frame {n} is {frame.shape[1]}x{frame.shape[0]} px, the "
                              f"first {size[1]}x{size[0]}")
        grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        small = cv2.resize(grey, _analysis_scale(size[1], size[0]),
                           interpolation=cv2.INTER_AREA).astype(np.float64)
        mx = small if mx is None else np.maximum(mx, small)
        s1 = small if s1 is None else s1 + small
        s2 = small**2 if s2 is None else s2 + small**2
        n += 1
    if n == 0 or mx is None or s1 is None or s2 is None or size is None:
        raise InvalidCase("no frames to estimate the field of view from")
    h, w = size
    std = np.sqrt(np.maximum(s2 / n - (s1 / n) ** 2, 0.0))
    inside = ~((mx < FOV_DARK_LEVEL) & (std < FOV_STILL_STD))
    src: NDArray[np.uint8] = np.asarray(inside, dtype=np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(src, connectivity=8)
    if count < 2:
        raise InvalidCase("the video is dark and still everywhere: no field of view found")
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = (labels == best).astype(np.uint8)
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(region)
    cv2.drawContours(filled, contours, -1, 1, cv2.FILLED)
    sh, sw = filled.shape
    fraction = float(filled.mean())
    figures = {"frames": float(n), "inside_fraction": fraction}
    if fraction >= 0.995:
        return FieldOfView(), figures
    sx, sy = w / sw, h / sh
    contour = max(contours, key=cv2.contourArea)
    (ccx, ccy), cr = cv2.minEnclosingCircle(contour)
    disc = FieldOfView("circle", circle=((ccx + 0.5) * sx, (ccy + 0.5) * sy,
                                          (cr + 0.5) * (sx + sy) / 2))
    disc_small = FieldOfView("circle", circle=(ccx + 0.5, ccy + 0.5, cr + 0.5)).mask(sw, sh)
    if (filled.astype(bool) & disc_small).sum() / max(1, disc_small.sum()) >= 0.97:
        return disc, figures
    hull = cv2.convexHull(contour)[:, 0, :]
    pts = tuple(((float(x) + 0.5) * sx, (float(y) + 0.5) * sy) for x, y in hull)
    return FieldOfView("polygon", points=pts), figures


def estimate_vignetting(frames: Iterable[NDArray[np.uint8]],
                        fov: FieldOfView | None = None, quantile: float = 0.9,
                        bins: int = VIGNETTING_BINS) -> Vignetting:
    """The vignetting profile of a scope from its (cropped) video.

    Self-consistency over frames: each frame's red channel (mucosa is red; see
    :class:`~breathvl.perception.lumens.LumenDetector`) is divided by its robust
    maximum (99th percentile inside the field of view), which removes the auto
    exposure. At each pixel the ``quantile`` over frames is the brightness of a wall
    near the scope seen there: lumens (dark) move from frame to frame, so a high
    quantile keeps the wall and drops them. The profile is the median of that
    image over rings around the field of view's centre (the frame centre for a full
    field; an off-centre optical axis is not estimated: a search of the centre that
    best explains the rings chose worse centres on the SDU videos), made non-increasing outwards (each ring at least as bright as any ring
    outside it: optics darken monotonically towards the edge, and a darker inner
    ring means it held lumens too often) and normalized to the centre; its radii
    reach the farthest pixel of the field of view.

    Raises InvalidCase for fewer than 10 frames (too few for the quantile to drop
    the lumens), frames of changing size, or a frame too dark to normalize.
    """
    if not 0.5 <= quantile < 1.0:
        raise ValueError(f"quantile must be in [0.5, 1), got {quantile}")
    stack: list[NDArray[np.float32]] = []
    size = None
    inside_small: NDArray[np.bool_] | None = None
    for k, frame in enumerate(frames):
        if size is None:
            size = frame.shape[:2]
            sw, sh = _analysis_scale(size[1], size[0])
            inside = (fov or FieldOfView()).mask(size[1], size[0]).astype(np.uint8)
            inside_small = cv2.resize(inside, (sw, sh), interpolation=cv2.INTER_NEAREST) > 0
        elif frame.shape[:2] != size:
            raise InvalidCase(f"frame {k} is {frame.shape[1]}x{frame.shape[0]} px, the "
                              f"first {size[1]}x{size[0]}")
        assert inside_small is not None
        red = cv2.resize(frame[..., 0], (inside_small.shape[1], inside_small.shape[0]),
                         interpolation=cv2.INTER_AREA).astype(np.float32)
        top = float(np.percentile(red[inside_small], 99))
        if top < 10:
            continue  # a black frame (scope covered) says nothing about the optics
        stack.append(red / top)
    if size is None or inside_small is None or len(stack) < 10:
        raise InvalidCase(f"{len(stack)} usable frames: at least 10 are needed to "
                          f"estimate vignetting")
    wall = np.quantile(np.stack(stack), quantile, axis=0)
    h, w = size
    sh, sw = inside_small.shape
    yy, xx = np.mgrid[0:sh, 0:sw]
    px = ((xx + 0.5) * w / sw)[inside_small]
    py = ((yy + 0.5) * h / sh)[inside_small]
    vals = wall[inside_small].astype(np.float64)
    if fov is not None and fov.kind == "circle":
        assert fov.circle is not None
        cx, cy = fov.circle[0], fov.circle[1]
    else:
        cx, cy = float(px.mean()), float(py.mean())
    radii, gain, _ = _radial_profile(np.hypot(px - cx, py - cy), vals, bins)
    # optics darken monotonically towards the edge; a ring brighter than one inside
    # it means the inner ring held lumens too often (a scope kept on the lumen)
    g = np.maximum.accumulate(np.maximum(np.array(gain), 1e-3)[::-1])[::-1]
    g = g / g.max()
    return Vignetting(centre=(float(cx), float(cy)), radii=tuple(radii),
                      gain=tuple(float(v) for v in g), frames=len(stack))


def cropped_frames(video: str | Path, optics: ScopeOptics, every: int = 1
                   ) -> Iterator[NDArray[np.uint8]]:
    """Every ``every``-th frame of ``video`` (frame 0 first), cut to ``optics``' crop."""
    for i, frame in enumerate(read_frames(video)):
        if i % every == 0:
            yield optics.cropped(frame)


def calibrate_from_video(video: str | Path, optics: ScopeOptics, every: int = 1
                         ) -> tuple[ScopeOptics, dict[str, float]]:
    """``optics`` (its crop, and its field of view if it has one) completed from the
    scope's own video, as ``breathvl camera calibrate`` does: the field of view
    (:func:`estimate_fov` over every frame, only where ``optics`` has none) and the
    vignetting (:func:`estimate_vignetting` over every ``every``-th frame). Returns
    the optics and the field-of-view figures ({} when the field of view was given)."""
    fov = optics.fov
    figures: dict[str, float] = {}
    if fov is None:
        fov, figures = estimate_fov(cropped_frames(video, optics))
    vig = estimate_vignetting(cropped_frames(video, optics, every), fov)
    return replace(optics, fov=fov, vignetting=vig), figures


def _radial_profile(r: NDArray[np.float64], vals: NDArray[np.float64], bins: int
                    ) -> tuple[list[float], list[float], float]:
    """Ring centres (px, ``bins`` rings out to the farthest ``r``), the median of
    ``vals`` per ring (rings of fewer than 3 values left out), and the mean absolute
    residual of ``vals`` about their ring's median."""
    edges = np.linspace(0.0, float(r.max()) + 1e-6, bins + 1)
    which = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, bins - 1)
    radii, gain = [], []
    resid = 0.0
    for i in range(bins):
        sel = which == i
        if sel.sum() >= 3:
            m = float(np.median(vals[sel]))
            radii.append(0.5 * (edges[i] + edges[i + 1]))
            gain.append(m)
            resid += float(np.abs(vals[sel] - m).sum())
    return radii, gain, resid / max(1, len(vals))
