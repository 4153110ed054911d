"""Per-case scope looks: the ways real bronchoscope video differs from the renderer.

Opt-in (``CaseSettings(scope="varied")``, ``breathvl sim case --scope varied``): each
case draws one :class:`ScopeLook` from its seed, and :func:`apply_scope_look` applies
it to every frame after rendering, exposure and degradations. It is an image-only
change: poses, depth and labels stay those of the renderer, except that landmarks
outside the field-of-view mask (:func:`fov_mask`) are not labelled.

In the order applied to a frame:

1. specular highlights where the surface faces the camera (normals from the depth),
2. mucus and fluid films: faint bright streaks and low-contrast translucent blobs,
3. vignetting: a smooth radial fall-off, 1 at the centre,
4. light colour and gain: per-channel white balance, an overall gain, clipped at 255,
5. texture contrast: local contrast scaled around a blurred copy,
6. blur: a Gaussian of the drawn sigma,
7. the field-of-view mask: black (with a little sensor noise) outside,
8. JPEG-like compression: encoded and decoded with OpenCV at the drawn quality.

Distances in the image are relative to the half diagonal (the distance from the
image centre to a corner), so that a look means the same at every image size.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase

SCOPES = ("renderer", "varied")
"""The values of ``CaseSettings.scope``: ``renderer`` = the frames as rendered,
``varied`` = a per-case :class:`ScopeLook`."""
MASKS = ("none", "circle", "octagon")
NOMINAL_FOCAL = 127.0 / 200.0
"""Focal length as a fraction of the image width assumed to turn depth into surface
normals (the generator's default camera; the highlights need no exact optics)."""
_SEED_SALT = 60_493  # a stream of its own: not the phantom's, trajectory's or degrader's


class UnknownScope(InvalidCase, ValueError):
    """A ``scope`` setting other than those in :data:`SCOPES`."""


def check_scope(scope: str) -> str:
    """``scope`` if it is one of :data:`SCOPES`; raises UnknownScope otherwise."""
    if scope not in SCOPES:
        raise UnknownScope(f"scope must be one of {', '.join(SCOPES)}, got {scope!r} "
                           "(renderer = the frames as rendered, varied = a per-case scope look)")
    return scope


@dataclass(frozen=True)
class ScopeLook:
    """How one case's scope looks (drawn by :func:`draw_scope_look`).

    Attributes:
        seed: the case seed it was drawn from; also seeds the film geometry and the
            per-frame noise of :func:`apply_scope_look`.
        mask: field-of-view shape: ``none``, ``circle`` or ``octagon`` (regular, edges
            along the image axes and diagonals, cut off by the image border).
        mask_radius: radius of the circle / apothem of the octagon, fraction of the
            half diagonal, 0.5-0.75 (ignored for ``none``; below about 0.7 on a square
            image all four edges are black, above it only the corners).
        mask_noise: sensor noise outside the mask, standard deviation in 8-bit
            levels, 0.5-2.0.
        vignetting_corner: brightness factor at the image corners, 0.45-0.95 (1 at
            the centre).
        vignetting_power: exponent p of the fall-off ``1 - (1 - corner) · ρ^p``
            (ρ = distance from the centre / half diagonal), 2-4.
        white_balance: (red, green, blue) channel factors, 0.85-1.1, 0.7-1.05, 0.7-1.35 (mucosa
            stays red to purple or blue, as on the real SDU videos; never yellow-green).
        gain: overall brightness factor, 0.6-1.5 (results clipped at 255, so bright
            cases over-expose).
        specular: added highlight strength, fraction of full scale at a pixel whose
            surface faces the camera squarely, 0-0.6.
        shininess: exponent of the highlight lobe (larger = smaller spots), 30-120.
        streaks: number of faint bright mucus streaks, 0-3.
        blobs: number of translucent fluid blobs, 0-4.
        film_opacity: opacity of streaks and blobs at their centre, 0.04-0.25.
        contrast: factor on the local contrast around a blurred copy, 0.6-1.6.
        blur_sigma: Gaussian blur, px, 0-1.5.
        jpeg_quality: OpenCV JPEG quality, 35-95.
    """

    seed: int
    mask: str
    mask_radius: float
    mask_noise: float
    vignetting_corner: float
    vignetting_power: float
    white_balance: tuple[float, float, float]
    gain: float
    specular: float
    shininess: float
    streaks: int
    blobs: int
    film_opacity: float
    contrast: float
    blur_sigma: float
    jpeg_quality: int


def draw_scope_look(seed: int) -> ScopeLook:
    """The scope look of the case with ``seed`` (>= 0); the same seed, the same look."""
    rng = np.random.default_rng((seed, _SEED_SALT))

    def u(lo: float, hi: float) -> float:
        return round(float(rng.uniform(lo, hi)), 4)

    mask = MASKS[int(rng.choice(len(MASKS), p=[0.4, 0.35, 0.25]))]
    return ScopeLook(
        seed=seed,
        mask=mask,
        mask_radius=u(0.5, 0.75),
        mask_noise=u(0.5, 2.0),
        vignetting_corner=u(0.45, 0.95),
        vignetting_power=u(2.0, 4.0),
        white_balance=(u(0.85, 1.1), u(0.7, 1.05), u(0.7, 1.35)),
        gain=round(float(np.exp(rng.uniform(np.log(0.6), np.log(1.5)))), 4),
        specular=u(0.0, 0.6),
        shininess=u(30.0, 120.0),
        streaks=int(rng.integers(0, 4)),
        blobs=int(rng.integers(0, 5)),
        film_opacity=u(0.04, 0.25),
        contrast=u(0.6, 1.6),
        blur_sigma=u(0.0, 1.5),
        jpeg_quality=int(rng.integers(35, 96)),
    )


def _radius(height: int, width: int) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                              NDArray[np.float64]]:
    """Pixel-centre offsets from the image centre and their distance, in half diagonals."""
    half_diag = 0.5 * float(np.hypot(width, height))
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    dx = (xx + 0.5 - width / 2.0) / half_diag
    dy = (yy + 0.5 - height / 2.0) / half_diag
    return dx, dy, np.hypot(dx, dy)


def fov_mask(look: ScopeLook, height: int, width: int) -> NDArray[np.bool_]:
    """(H, W) bool, True where the scope sees (inside the field-of-view mask)."""
    return _fov_mask(look.mask, look.mask_radius, height, width).copy()


@lru_cache(maxsize=8)
def _fov_mask(mask: str, radius: float, height: int, width: int) -> NDArray[np.bool_]:
    dx, dy, r = _radius(height, width)
    if mask == "circle":
        m = r <= radius
    elif mask == "octagon":
        c = np.sqrt(0.5)
        m = ((np.abs(dx) <= radius) & (np.abs(dy) <= radius)
             & (c * (np.abs(dx) + np.abs(dy)) <= radius))
    else:
        m = np.ones((height, width), dtype=bool)
    m.setflags(write=False)
    return m


@lru_cache(maxsize=8)
def _vignette(corner: float, power: float, height: int, width: int) -> NDArray[np.float32]:
    _, _, r = _radius(height, width)
    v = (1.0 - (1.0 - corner) * r ** power).astype(np.float32)[..., None]
    v.setflags(write=False)
    return v


def vignetting(look: ScopeLook, height: int, width: int) -> NDArray[np.float32]:
    """(H, W) brightness factor of the look's vignetting: 1 at the centre, about
    ``vignetting_corner`` at the corners (exactly at the corner points)."""
    return _vignette(look.vignetting_corner, look.vignetting_power, height, width)[..., 0].copy()


def _specular(depth: NDArray[np.float32], shininess: float) -> NDArray[np.float32]:
    """(H, W) highlight lobe in [0, 1] where the wall faces the camera.

    The score of a pixel is |n · ray| (normals of the slightly smoothed depth map under
    :data:`NOMINAL_FOCAL`) times an inverse-square fall-off from the nearest walls;
    the lobe is (score / its 99.7th percentile)^shininess, clipped at 1, so that each
    frame's most camera-facing near wall glints, in small spots for a large exponent.
    """
    h, w = depth.shape
    hit = depth > 0
    if hit.sum() < 16:
        return np.zeros((h, w), dtype=np.float32)
    z = cv2.GaussianBlur(np.where(hit, depth, float(np.median(depth[hit]))).astype(np.float32),
                         (0, 0), 1.0).astype(np.float64)
    f = NOMINAL_FOCAL * w
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(xx + 0.5 - w / 2.0) / f, (yy + 0.5 - h / 2.0) / f, np.ones_like(xx)],
                    axis=-1)
    pts = rays * z[..., None]
    n = np.cross(np.gradient(pts, axis=1), np.gradient(pts, axis=0))
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    facing = np.abs((n * rays).sum(axis=-1))
    near = float(np.percentile(z[hit], 5))
    score = facing * np.clip((near / np.maximum(z, 1e-6)) ** 2, 0.0, 1.0)
    score[hit == 0] = 0.0
    b = 3  # the smoothing flattens the depth at the border: no normals there
    score[:b] = score[-b:] = 0.0
    score[:, :b] = score[:, -b:] = 0.0
    top = float(np.percentile(score, 99.7))
    if top <= 0:
        return np.zeros((h, w), dtype=np.float32)
    return (np.clip(score / top, 0.0, 1.0) ** shininess).astype(np.float32)


@lru_cache(maxsize=8)
def _films(seed: int, streaks: int, blobs: int, height: int, width: int
           ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(H, W) streak and blob opacity maps in [0, 1], fixed for the case."""
    rng = np.random.default_rng((seed, _SEED_SALT, 1))
    dx, dy, _ = _radius(height, width)
    streak = np.zeros((height, width), dtype=np.float64)
    for _ in range(streaks):
        cx, cy = rng.uniform(-0.5, 0.5, 2)
        ang = rng.uniform(0.0, np.pi)
        length, thick = rng.uniform(0.2, 0.6), rng.uniform(0.006, 0.02)
        along = (dx - cx) * np.cos(ang) + (dy - cy) * np.sin(ang)
        across = -(dx - cx) * np.sin(ang) + (dy - cy) * np.cos(ang)
        streak = np.maximum(streak, np.exp(-(across / thick) ** 2 - (along / length) ** 8))
    blob = np.zeros((height, width), dtype=np.float64)
    for _ in range(blobs):
        cx, cy = rng.uniform(-0.55, 0.55, 2)
        rx, ry = rng.uniform(0.06, 0.25, 2)
        blob = np.maximum(blob, np.exp(-(((dx - cx) / rx) ** 2 + ((dy - cy) / ry) ** 2) ** 2))
    s, b = streak.astype(np.float32), blob.astype(np.float32)
    s.setflags(write=False)
    b.setflags(write=False)
    return s, b


def apply_scope_look(rgb: NDArray[np.uint8], depth: NDArray[np.float32], look: ScopeLook,
                     frame_index: int) -> NDArray[np.uint8]:
    """The frame as the scope of ``look`` would show it.

    Args:
        rgb: (H, W, 3) uint8 RGB, the rendered (exposed, degraded) frame.
        depth: (H, W) float32 z-depth, mm, 0 where nothing is hit (for the highlights).
        look: the case's look.
        frame_index: index of the frame in the case (seeds its sensor noise, so a
            frame always comes out the same).
    Returns:
        (H, W, 3) uint8 RGB, a new array.
    """
    h, w = rgb.shape[:2]
    img = rgb.astype(np.float32) / 255.0
    if look.specular > 0:
        img += look.specular * _specular(depth, look.shininess)[..., None]
    streak, blob = _films(look.seed, look.streaks, look.blobs, h, w)
    if look.streaks or look.blobs:
        a = look.film_opacity
        soft = cv2.GaussianBlur(img, (0, 0), max(1.0, 0.03 * min(h, w)))
        tint = np.array([0.95, 0.92, 0.80], dtype=np.float32)
        img = img + a * streak[..., None] * (tint - np.clip(img, 0.0, 1.0))
        m = (a * blob)[..., None]
        img = img * (1 - m) + m * (0.7 * soft + 0.3 * tint * float(soft.mean()) * 1.5)
    img *= _vignette(look.vignetting_corner, look.vignetting_power, h, w)
    img *= np.asarray(look.white_balance, dtype=np.float32) * look.gain
    img = np.clip(img, 0.0, 1.0)
    if look.contrast != 1.0:
        base = cv2.GaussianBlur(img, (0, 0), max(1.0, 0.04 * min(h, w)))
        img = np.clip(base + look.contrast * (img - base), 0.0, 1.0)
    if look.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), look.blur_sigma)
    out = (img * 255.0 + 0.5).astype(np.uint8)
    inside = _fov_mask(look.mask, look.mask_radius, h, w)
    if not inside.all():
        noise = np.random.default_rng((look.seed, _SEED_SALT, 2, frame_index))
        dark = np.abs(noise.normal(0.0, look.mask_noise, (h, w, 3)))
        out[~inside] = np.clip(dark[~inside] + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality])
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
    if decoded is None:  # pragma: no cover - OpenCV always has its JPEG codec
        return out
    return np.asarray(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB), dtype=np.uint8)
