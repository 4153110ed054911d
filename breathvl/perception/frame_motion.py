"""Camera motion between consecutive frames, read from the wall's texture alone.

Vessels, folds and cartilage rings turn with the scope's roll and stream past with
its advance. Corners of the previous frame are tracked into the current one with
pyramidal Lucas-Kanade on the frame divided by its own blurred copy (the texture
without the shading of the lumen, which does not turn with the roll); a
forward-backward check drops the bad tracks, and saturated and dark pixels
(specular highlights, the black lumen) are masked. A camera rotation is fitted to
the tracks with RANSAC.

Conventions (camera axes as :class:`breathvl.geometry.Pose`: OpenCV, x right, y
down, z forward):

* ``FrameMotion.rotation`` is ``R_rel = R_{k-1}^T R_k`` for the camera-to-world
  rotations ``R_{k-1}`` (previous frame) and ``R_k`` (current frame): its columns
  are camera k's axes in camera k-1's coordinates, and a point maps as
  ``X_{k-1} = R_rel X_k + t_rel``. ``Pose(R_{k-1} @ R_rel, ...)`` is camera k.
* ``roll_rad`` is the twist of ``R_rel`` about the optical axis (swing-twist
  split ``R_rel = R_swing Rz(roll)``, right-handed about +z: a positive roll turns
  camera x towards camera y, so the scene turns the other way in the image,
  counter-clockwise on the screen).
* ``pitch_yaw_rad`` is where camera k's optical axis points in camera k-1:
  ``(atan2(-d_y, d_z), atan2(d_x, d_z))`` for ``d = R_rel[:, 2]``, i.e. the
  right-handed angles about +x (pitch, positive tilts the view up, towards -y)
  and about +y (yaw, positive turns it right, towards +x). ``heading_rad`` is
  the angle between the two optical axes.
* ``translation_mm`` is ``t_rel = R_{k-1}^T (p_k - p_{k-1})``, camera k's centre in
  camera k-1 coordinates, in the depth map's units (mm), only with a depth map;
  ``advance_mm`` is its z (positive: the scope moved forward).

The fitted model (``FrameMotionSettings.model``):

* ``radial`` (the default): the rotation whose derotated tracks lie on the lines
  from the focus of expansion through the current points: the advance's flow
  (along those lines, of a length set by the unknown depth) is left free, and only
  each track's component across its line constrains the rotation. RANSAC over
  triples of tracks (linear in a small rotation, the focus at the principal
  point), then Gauss-Newton on the inliers for the rotation and the focus (held
  near the principal point by a prior, ``foe_sigma``: the scope mostly advances
  along its axis).
* ``rotation``: the rotation that maps the previous frame's rays onto the current ones
  (Kabsch, RANSAC over pairs); the advance's flow counts against it.
* ``similarity``: a 2-D similarity about the principal point (OpenCV's partial
  affine RANSAC): roll from its rotation, pitch and yaw from its shift.
* ``essential``: the essential matrix (five-point RANSAC, ``cv2.findEssentialMat``)
  and ``cv2.recoverPose``.

docs/frame-motion.md has the measured comparison.
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics

FloatArray = NDArray[np.float64]
MODELS = ("radial", "rotation", "similarity", "essential")


@dataclass(frozen=True)
class FrameMotion:
    """The camera's motion from frame k-1 to frame k (conventions: module docstring).

    Attributes:
        rotation: (3, 3) float64, ``R_rel = R_{k-1}^T R_k``, camera k's axes in
            camera k-1 coordinates.
        roll_rad: twist of ``rotation`` about the optical axis, rad, in (-pi, pi].
        pitch_yaw_rad: (pitch, yaw), rad: camera k's optical axis in camera k-1,
            right-handed about +x and +y.
        heading_rad: angle between the two optical axes, rad, >= 0.
        translation_mm: (3,) float64, camera k's centre in camera k-1 coordinates,
            in the depth map's units (mm), or None without a depth map.
        advance_mm: ``translation_mm[2]``, or None without a depth map.
        direction: (3,) float64 unit vector of the translation in camera k-1
            coordinates (from the depth fit, or from the essential matrix of the
            pair), or None.
        inliers: tracks that agree with the fitted model.
        tracks: tracks that passed the forward-backward check.
        residual_px: median model error of the inliers, px.
        quality: in [0, 1]; higher means the estimate is more likely right.
    """

    rotation: FloatArray
    roll_rad: float
    pitch_yaw_rad: tuple[float, float]
    heading_rad: float
    translation_mm: FloatArray | None
    advance_mm: float | None
    direction: FloatArray | None
    inliers: int
    tracks: int
    residual_px: float
    quality: float


@dataclass(frozen=True)
class FrameMotionSettings:
    """Parameters of :class:`FrameMotionEstimator` (chosen on the tuning cases of
    docs/frame-motion.md).

    Attributes:
        model: ``radial``, ``rotation``, ``similarity`` or ``essential`` (module
            docstring).
        channel: ``green`` (the vessels' contrast on red mucosa) or ``gray``.
        flatten_sigma_px: the tracked image is the channel divided by its blur at
            this sigma, px (0: the channel as it is).
        flatten_gain: contrast of the flattened image (1 = the ratio's own).
        foe_sigma: ``radial`` only: the focus of expansion is refined with the rotation,
            held near the principal point with this prior, normalized units (0: at
            the principal point).
        refine_iterations: Gauss-Newton steps of the ``radial`` fit on its inliers.
        max_features: corners detected per frame.
        detect_half: corners are found on a half-size copy (faster, coarser).
        feature_quality: ``qualityLevel`` of ``cv2.goodFeaturesToTrack``.
        min_distance_px: least distance between corners, px.
        block_px: corner detector's block size, px.
        window_px: Lucas-Kanade window, px (odd).
        pyramid_levels: Lucas-Kanade pyramid levels above the frame.
        lk_iterations: most Lucas-Kanade iterations per pyramid level.
        fb_max_px: largest forward-backward error of a kept track, px.
        ransac_px: inlier threshold of the model fit, px.
        ransac_iterations: hypotheses of the RANSAC.
        min_tracks: fewer kept tracks and there is no estimate.
        min_inliers: fewer inliers and there is no estimate.
        saturated_level: a pixel with a channel at or above it is a highlight (0-255).
        dark_level: a pixel whose red channel is below it is too dark (the lumen).
        mask_margin_px: masked regions grow by this, px (highlight borders).
        min_valid_fraction: fewer usable pixels and the frame gives no estimate.
        good_inliers: inlier count at which the count no longer limits quality.
        good_residual_px: residual at which the residual halves quality.
    """

    model: str = "radial"
    channel: str = "green"
    flatten_sigma_px: float = 8.0
    flatten_gain: float = 3.0
    foe_sigma: float = 0.3
    refine_iterations: int = 3
    max_features: int = 100
    detect_half: bool = True
    feature_quality: float = 0.01
    min_distance_px: float = 7.0
    block_px: int = 7
    window_px: int = 11
    pyramid_levels: int = 3
    lk_iterations: int = 20
    fb_max_px: float = 1.0
    ransac_px: float = 1.5
    ransac_iterations: int = 64
    min_tracks: int = 12
    min_inliers: int = 15
    saturated_level: int = 250
    dark_level: int = 12
    mask_margin_px: int = 6
    min_valid_fraction: float = 0.2
    good_inliers: int = 60
    good_residual_px: float = 1.0

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {', '.join(MODELS)}, got {self.model!r}")
        if self.channel not in ("green", "gray"):
            raise ValueError(f"channel must be green or gray, got {self.channel!r}")


def swing_twist(rotation: FloatArray) -> tuple[float, tuple[float, float], float]:
    """(roll, (pitch, yaw), heading) of a relative rotation, rad (module docstring)."""
    r = np.asarray(rotation, dtype=np.float64)
    # twist about z of R = R_swing Rz(roll): the quaternion's (w, z) part
    w4 = 1.0 + r[0, 0] + r[1, 1] + r[2, 2]  # 4 w^2
    z4 = r[1, 0] - r[0, 1]  # 4 w z
    roll = 2.0 * float(np.arctan2(z4, w4)) if abs(w4) + abs(z4) > 1e-12 else np.pi
    roll = float(np.arctan2(np.sin(roll), np.cos(roll)))
    d = r[:, 2]
    pitch = float(np.arctan2(-d[1], d[2]))
    yaw = float(np.arctan2(d[0], d[2]))
    heading = float(np.arccos(np.clip(d[2], -1.0, 1.0)))
    return roll, (pitch, yaw), heading


# -- model fits: previous rays -> current rays --------------------------------------
@dataclass
class _Fit:
    rotation: FloatArray  # R_{k-1}^T R_k
    inliers: NDArray[np.bool_]
    errors_px: FloatArray
    direction: FloatArray | None = None


_FitFn = Callable[[FloatArray, FloatArray, FrameMotionSettings, np.random.Generator, float],
                  "_Fit | None"]


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """a x b over the last axis (numpy's cross is slow on small arrays)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _rays(m: FloatArray) -> FloatArray:
    r = np.column_stack([m, np.ones(len(m))])
    return np.asarray(r / np.linalg.norm(r, axis=1, keepdims=True))


def _kabsch(p: FloatArray, q: FloatArray) -> FloatArray:
    """(M, N, 3) rays p (current) and q (previous) -> (M, 3, 3) rotations R with
    R p ≈ q (least squares)."""
    h = np.einsum("mni,mnj->mij", p, q)
    u, _, vt = np.linalg.svd(h)
    det = np.linalg.det(np.einsum("mji,mkj->mik", vt, u))
    fix = np.ones((len(h), 3))
    fix[:, 2] = np.sign(det)
    return np.asarray(np.einsum("mji,mj,mkj->mik", vt, fix, u))


def _triads(a: FloatArray, b: FloatArray) -> FloatArray:
    """(M, 3, 3) orthonormal frames with columns a, a x b, a x (a x b), normalized."""
    c = np.cross(a, b)
    c /= np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
    return np.stack([a, c, np.cross(a, c)], axis=2)


def _rotation_errors_px(rotations: FloatArray, r0: FloatArray, m1: FloatArray,
                        f: float) -> FloatArray:
    """(M, N) px between R^T r0 projected and the current points."""
    q = np.matmul(r0, rotations)  # (M, N, 3): rows R^T r0
    z = np.maximum(q[..., 2], 1e-6)
    dx = q[..., 0] / z - m1[:, 0]
    dy = q[..., 1] / z - m1[:, 1]
    return np.asarray(np.sqrt(dx * dx + dy * dy) * f)


def _fit_rotation(m0: FloatArray, m1: FloatArray, s: FrameMotionSettings,
                  rng: np.random.Generator, f: float) -> _Fit | None:
    n = len(m0)
    r0, r1 = _rays(m0), _rays(m1)
    i = rng.integers(0, n, s.ransac_iterations)
    j = (i + rng.integers(1, n, s.ransac_iterations)) % n
    # the two-track rotations: R r1[i] = r0[i], R r1[j] in the plane of r0[i], r0[j]
    hyp = np.matmul(_triads(r0[i], r0[j]), np.transpose(_triads(r1[i], r1[j]), (0, 2, 1)))
    err = _rotation_errors_px(hyp, r0, m1, f)
    best = int(np.argmin(np.minimum(err, s.ransac_px).sum(axis=1)))  # MSAC
    inl, e = err[best] < s.ransac_px, err[best]
    rot = hyp[best]
    for _ in range(2):
        if inl.sum() < 3:
            return None
        rot = _kabsch(r1[inl][None], r0[inl][None])[0]
        e = _rotation_errors_px(rot[None], r0, m1, f)[0]
        inl = e < s.ransac_px
    return _Fit(rot, inl, e)


def _radial_errors_px(q: FloatArray, m1: FloatArray, f: float) -> FloatArray:
    """(..., N) px of the derotated previous rays ``q`` (..., N, 3) from the lines
    through the principal point and the current points."""
    z = np.where(np.abs(q[..., 2]) > 1e-9, q[..., 2], 1e-9)
    cross = q[..., 0] / z * m1[:, 1] - q[..., 1] / z * m1[:, 0]
    return np.asarray(np.abs(cross) / np.maximum(np.linalg.norm(m1, axis=1), 1e-3) * f)


def _radial_rows(q: FloatArray, m1: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rows ``a · d = b`` of the radial constraint for a small rotation ``d`` of the
    derotated rays ``q`` (N, 3): ``q' = q + q x d`` lies on the plane of the optical
    axis and the current point."""
    a = np.column_stack([-q[:, 2] * m1[:, 0], -q[:, 2] * m1[:, 1],
                         q[:, 0] * m1[:, 0] + q[:, 1] * m1[:, 1]])
    b = -(q[:, 0] * m1[:, 1] - q[:, 1] * m1[:, 0])
    return a, b


def _fit_radial(m0: FloatArray, m1: FloatArray, s: FrameMotionSettings,
                rng: np.random.Generator, f: float) -> _Fit | None:
    n = len(m0)
    r0 = _rays(m0)
    a, b = _radial_rows(r0, m1)
    idx = rng.integers(0, n, (s.ransac_iterations, 3))
    a1, a2, a3 = a[idx[:, 0]], a[idx[:, 1]], a[idx[:, 2]]
    c23, c31, c12 = _cross(a2, a3), _cross(a3, a1), _cross(a1, a2)
    det = np.sum(a1 * c23, axis=1)
    good = np.abs(det) > 1e-9
    det = np.where(good, det, 1.0)
    d = (b[idx[:, 0], None] * c23 + b[idx[:, 1], None] * c31
         + b[idx[:, 2], None] * c12) / det[:, None]  # Cramer's rule, each triple
    err = _radial_errors_px(r0[None] + _cross(r0[None], d[:, None, :]), m1, f)
    score = np.where(good, np.minimum(err, s.ransac_px).sum(axis=1), np.inf)
    best = int(np.argmin(score))
    rot = np.asarray(cv2.Rodrigues(d[best])[0], dtype=np.float64)
    inl = err[best] < s.ransac_px
    foe = np.zeros(2)
    free = s.foe_sigma > 0
    w_prior = (s.ransac_px / f) / s.foe_sigma if free else 0.0
    r = err[best] / f
    for _ in range(s.refine_iterations):
        if inl.sum() < 6:
            return None
        r, j_rot, j_foe = _foe_residuals(rot, r0[inl], m1[inl], foe)
        if free:
            jac = np.hstack([j_rot, j_foe])
            h = jac.T @ jac
            h[3:, 3:] += w_prior * w_prior * np.eye(2)
            g = jac.T @ r
            g[3:] += w_prior * w_prior * foe
        else:
            h, g = j_rot.T @ j_rot, j_rot.T @ r
        try:
            step = -np.linalg.solve(h, g)
        except np.linalg.LinAlgError:
            return None
        rot = rot @ np.asarray(cv2.Rodrigues(step[:3])[0], dtype=np.float64)
        if free:
            foe = foe + step[3:]
        r = np.abs(_foe_residuals(rot, r0, m1, foe, jacobians=False)[0])
        inl = r * f < s.ransac_px
    return _Fit(rot, inl, r * f)


def _foe_residuals(rot: FloatArray, r0: FloatArray, m1: FloatArray, foe: FloatArray,
                   jacobians: bool = True) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distances (normalized units) of the derotated previous points
    ``R^T r0`` from the lines through the focus of expansion ``foe`` and the
    current points ``m1``; with their Jacobians in a small rotation ``d`` (the
    derotated rays become ``R(d)^T R^T r0``), (N, 3), and in the focus, (N, 2)."""
    q = r0 @ rot
    qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
    px, py = qx / qz, qy / qz
    ax, ay = m1[:, 0] - foe[0], m1[:, 1] - foe[1]
    inv = 1.0 / np.maximum(np.sqrt(ax * ax + ay * ay), 1e-3)
    res = ((px - foe[0]) * ay - (py - foe[1]) * ax) * inv
    if not jacobians:
        return res, res, res
    iz2 = 1.0 / (qz * qz)
    # d(px, py)/dd for R(d)^T q = q + q x d, then d(res)/d(px, py) = (ay, -ax) * inv
    j_rot = np.empty((len(q), 3))
    j_rot[:, 0] = (ay * qx * qy - ax * (qz * qz + qy * qy)) * iz2 * inv
    j_rot[:, 1] = (-ay * (qz * qz + qx * qx) + ax * qx * qy) * iz2 * inv
    j_rot[:, 2] = (ay * qy + ax * qx) / qz * inv
    j_foe = np.empty((len(q), 2))
    j_foe[:, 0] = (py - m1[:, 1]) * inv
    j_foe[:, 1] = (m1[:, 0] - px) * inv
    return res, j_rot, j_foe


def _rot_z(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _swing(pitch: float, yaw: float) -> FloatArray:
    """The rotation without twist that takes +z to the direction of (pitch, yaw)."""
    d = np.array([np.tan(yaw), -np.tan(pitch), 1.0])
    d /= np.linalg.norm(d)
    axis = np.cross([0.0, 0.0, 1.0], d)
    sn = float(np.linalg.norm(axis))
    if sn < 1e-12:
        return np.eye(3)
    return np.asarray(cv2.Rodrigues(axis / sn * np.arctan2(sn, d[2]))[0], dtype=np.float64)


def _fit_similarity(m0: FloatArray, m1: FloatArray, s: FrameMotionSettings,
                    rng: np.random.Generator, f: float) -> _Fit | None:
    a, b = m0 * f, m1 * f
    mat, mask = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC,
                                            ransacReprojThreshold=s.ransac_px,
                                            maxIters=200, confidence=0.99, refineIters=10)
    if mat is None or mask is None:
        return None
    theta = float(np.arctan2(mat[1, 0], mat[0, 0]))  # the image turns by -roll
    yaw = float(np.arctan(-mat[0, 2] / f))
    pitch = float(np.arctan(mat[1, 2] / f))
    err = np.linalg.norm(a @ mat[:, :2].T + mat[:, 2] - b, axis=1)
    return _Fit(_swing(pitch, yaw) @ _rot_z(-theta), mask.ravel() > 0, err)


def _fit_essential(m0: FloatArray, m1: FloatArray, s: FrameMotionSettings,
                   rng: np.random.Generator, f: float) -> _Fit | None:
    e, mask = cv2.findEssentialMat(m0, m1, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                   threshold=s.ransac_px / f)
    if e is None or mask is None or e.shape != (3, 3):
        return None
    _, r, t, mask2 = cv2.recoverPose(e, m0, m1, np.eye(3), mask=mask.copy())
    rot = np.asarray(r, dtype=np.float64).T  # recoverPose: X_k = r X_{k-1} + t
    direction = -(rot @ np.asarray(t, dtype=np.float64).ravel())
    x0 = np.column_stack([m0, np.ones(len(m0))])
    x1 = np.column_stack([m1, np.ones(len(m1))])
    lines = x0 @ e.T  # epipolar lines in the current frame
    err = np.abs(np.sum(lines * x1, axis=1)) / np.maximum(
        np.linalg.norm(lines[:, :2], axis=1), 1e-12) * f
    return _Fit(rot, mask2.ravel() > 0, err,
                direction / max(float(np.linalg.norm(direction)), 1e-12))


_FITS: dict[str, _FitFn] = {"radial": _fit_radial, "rotation": _fit_rotation,
                            "similarity": _fit_similarity, "essential": _fit_essential}


def _translation(rotation: FloatArray, m0: FloatArray, m1: FloatArray,
                 depth: NDArray[np.floating], k: Intrinsics) -> FloatArray | None:
    """Camera k's centre in camera k-1 coordinates, in the depth's units, from the
    pair's tracks (normalized coordinates in k-1 and k) and the rotation: linear
    least squares on the derotated flow, ``m1 - m0' = (m0' t'_z - t'_xy) / Z`` with
    ``m0'`` the derotated previous point, ``Z`` the current depth and ``t' = R^T t``."""
    q = np.column_stack([m0, np.ones(len(m0))]) @ rotation  # rows R^T r0
    m0r = q[:, :2] / q[:, 2:3]
    u = np.clip((m1[:, 0] * k.fx + k.cx).astype(np.int64), 0, k.width - 1)
    v = np.clip((m1[:, 1] * k.fy + k.cy).astype(np.int64), 0, k.height - 1)
    z = np.asarray(depth)[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < 6:
        return None
    z, m0r, m1 = z[ok], m0r[ok], m1[ok]
    n = len(z)
    a = np.zeros((2 * n, 3))
    a[0::2, 0] = -1.0 / z
    a[1::2, 1] = -1.0 / z
    a[0::2, 2] = m0r[:, 0] / z
    a[1::2, 2] = m0r[:, 1] / z
    rhs = (m1 - m0r).reshape(-1)
    w = np.ones(2 * n)
    sol: FloatArray = np.zeros(3)
    for _ in range(3):  # IRLS, Huber at 1 px
        sol = np.asarray(np.linalg.lstsq(a * w[:, None], rhs * w, rcond=None)[0],
                         dtype=np.float64)
        res = np.abs(a @ sol - rhs) * k.fx
        w = np.sqrt(np.minimum(1.0, 1.0 / np.maximum(res, 1e-9)))
    return np.asarray(rotation @ sol, dtype=np.float64)


class FrameMotionEstimator:
    """Frame-to-frame camera motion of one video, one frame at a time.

    Each frame is prepared once (the tracking image, its mask, its corners); the
    previous frame's are kept for the next pair (about 40 kB at 200 px). Not
    thread-safe; one per video stream.
    """

    def __init__(self, intrinsics: Intrinsics, settings: FrameMotionSettings | None = None,
                 seed: int = 0) -> None:
        self.intrinsics = intrinsics
        self.settings = settings or FrameMotionSettings()
        self._seed = seed
        s = self.settings
        self._win = (s.window_px, s.window_px)
        self._lk_criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                             s.lk_iterations, 0.03)
        self._kernel = cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * s.mask_margin_px + 1, 2 * s.mask_margin_px + 1))
        self._rng = np.random.default_rng(seed)
        self._prev: tuple[NDArray[np.uint8], NDArray[np.float32]] | None = None

    def reset(self) -> None:
        """Forget the previous frame (a cut in the video, a new session)."""
        self._rng = np.random.default_rng(self._seed)
        self._prev = None

    def state(self) -> dict[str, Any]:
        """What the next :meth:`update` depends on, JSON-ready (:meth:`restore` takes
        it back exactly): the previous frame's tracking image (PNG, base64), its
        corners (little-endian float32, base64) and the RANSAC's random state."""
        prev = None
        if self._prev is not None:
            ok, png = cv2.imencode(".png", self._prev[0])
            if not ok:
                raise RuntimeError("OpenCV could not encode the tracking image as PNG")
            prev = {"image": base64.b64encode(png.tobytes()).decode("ascii"),
                    "corners": base64.b64encode(
                        np.ascontiguousarray(self._prev[1], dtype="<f4").tobytes()
                    ).decode("ascii"),
                    "corners_shape": list(self._prev[1].shape)}
        return {"previous": prev, "rng": self._rng.bit_generator.state}

    def restore(self, state: dict[str, Any]) -> None:
        """Take back what :meth:`state` returned. Raises ValueError when it is
        malformed or its image is not this camera's size."""
        try:
            prev = state["previous"]
            rng = np.random.default_rng()
            rng.bit_generator.state = state["rng"]
            restored = None
            if prev is not None:
                png = np.frombuffer(base64.b64decode(prev["image"], validate=True), np.uint8)
                decoded = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
                k = self.intrinsics
                if decoded is None or decoded.shape != (k.height, k.width) or \
                        decoded.dtype != np.uint8:
                    raise ValueError(f"the tracking image is not {k.width}x{k.height} px, 8 bit")
                image: NDArray[np.uint8] = np.asarray(decoded, dtype=np.uint8)
                corners: NDArray[np.float32] = np.frombuffer(
                    base64.b64decode(prev["corners"], validate=True), "<f4"
                ).astype(np.float32).reshape(prev["corners_shape"])
                restored = (image, corners)
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed frame motion state: {e!r}") from None
        self._prev, self._rng = restored, rng

    def update(self, frame: NDArray[np.uint8],
               depth: NDArray[np.floating] | None = None) -> FrameMotion | None:
        """The motion from the previous frame given to :meth:`update` to ``frame``.

        Args:
            frame: (H, W, 3) uint8 RGB or (H, W) uint8 grey, the camera's size.
            depth: optional (H, W) z-depth of ``frame`` (mm, undistorted pinhole view,
                may be coarse), used only to scale the translation.
        Returns:
            The motion, or None for the first frame and whenever it cannot tell (too
            few corners or tracks: blur, a dark, saturated or flat frame, the wall
            against the tip).
        Raises:
            BadFrame: a frame, or a depth map, of another size, type or shape.
        """
        gray, valid = self._prepare(frame)
        if depth is not None and np.shape(depth) != gray.shape:
            raise BadFrame(f"depth is {np.shape(depth)} px but the frame "
                           f"{gray.shape[1]}x{gray.shape[0]} px")
        motion = None
        if valid is not None and self._prev is not None:
            motion = self._motion(*self._prev, gray, valid, depth)
        self._prev = None
        if valid is not None:
            found = self._corners(gray, valid)
            if found is not None:
                self._prev = (gray, found)
        return motion

    # -- steps ---------------------------------------------------------------------
    def _prepare(self, frame: NDArray[np.uint8]) -> tuple[NDArray[np.uint8],
                                                         NDArray[np.uint8] | None]:
        """The image to track and its mask of usable pixels (255; None: an unusable
        frame)."""
        k, s = self.intrinsics, self.settings
        f = np.asarray(frame)
        if f.dtype != np.uint8 or f.ndim not in (2, 3) or (f.ndim == 3 and f.shape[2] != 3):
            raise BadFrame(f"a frame must be (H, W, 3) RGB or (H, W) grey uint8, got "
                           f"{f.dtype} {f.shape}")
        if f.shape[:2] != (k.height, k.width):
            raise BadFrame(f"frame is {f.shape[1]}x{f.shape[0]} px but the camera is "
                           f"{k.width}x{k.height} px")
        u8 = np.uint8
        if f.ndim == 2:
            gray = np.ascontiguousarray(f)
            hi = lo = gray
        else:
            r, g, b = (np.asarray(c, dtype=u8) for c in cv2.split(f))
            gray = g if s.channel == "green" else np.asarray(
                cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), dtype=u8)
            hi = np.maximum(np.maximum(r, g), b)
            lo = r  # mucosa is red: a dark red channel is the lumen or no light
        bad = ((hi >= s.saturated_level) | (lo < s.dark_level)).astype(u8)
        if s.flatten_sigma_px > 0:
            gray = self._flatten(gray)
        if s.mask_margin_px > 0:
            bad = np.asarray(cv2.dilate(bad, self._kernel), dtype=u8)
        valid = np.asarray((1 - bad) * 255, dtype=u8)
        if cv2.countNonZero(valid) < s.min_valid_fraction * valid.size:
            return gray, None
        return gray, valid

    def _flatten(self, gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """``gray`` divided by its blur (at ``flatten_sigma_px``, computed on a 4x
        smaller copy), contrast ``flatten_gain``, about 128."""
        s = self.settings
        h, w = gray.shape
        small = np.asarray(cv2.resize(gray, (max(1, w // 4), max(1, h // 4)),
                                      interpolation=cv2.INTER_AREA), dtype=np.float32)
        small = np.asarray(cv2.GaussianBlur(small, (0, 0), s.flatten_sigma_px / 4.0),
                           dtype=np.float32)
        smooth = np.asarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR),
                            dtype=np.float32)
        smooth += 4.0
        out = np.asarray(cv2.divide(gray.astype(np.float32), smooth,
                                    scale=128.0 * s.flatten_gain), dtype=np.float32)
        out -= 128.0 * (s.flatten_gain - 1.0)
        np.clip(out, 0.0, 255.0, out=out)
        return out.astype(np.uint8)

    def _motion(self, prev: NDArray[np.uint8], p0: NDArray[np.float32],
                gray: NDArray[np.uint8], valid: NDArray[np.uint8],
                depth: NDArray[np.floating] | None) -> FrameMotion | None:
        """The pair's motion from the previous frame's corners ``p0`` tracked into
        ``gray``."""
        s, k = self.settings, self.intrinsics
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, winSize=self._win,
                                              maxLevel=s.pyramid_levels,
                                              criteria=self._lk_criteria)
        p0b, st0, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1, p0.copy(), winSize=self._win,
                                               maxLevel=s.pyramid_levels,
                                               criteria=self._lk_criteria,
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        a, b = p0.reshape(-1, 2), p1.reshape(-1, 2)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - a, axis=1)
        keep = (st1.ravel() == 1) & (st0.ravel() == 1) & (fb < s.fb_max_px)
        keep &= (b[:, 0] > -0.5) & (b[:, 0] < k.width - 0.5) & (b[:, 1] > -0.5) & (
            b[:, 1] < k.height - 0.5)
        xi = np.clip(np.rint(b[:, 0]).astype(np.int64), 0, k.width - 1)
        yi = np.clip(np.rint(b[:, 1]).astype(np.int64), 0, k.height - 1)
        keep &= valid[yi, xi] > 0
        n_tracks = int(keep.sum())
        if n_tracks < s.min_tracks:
            return None
        m0 = self._normalized(a[keep].astype(np.float64))
        m1 = self._normalized(b[keep].astype(np.float64))
        fit = _FITS[s.model](m0, m1, s, self._rng, k.fx)
        if fit is None or int(fit.inliers.sum()) < s.min_inliers:
            return None
        inl = fit.inliers
        n_in = int(inl.sum())
        residual = float(np.median(fit.errors_px[inl]))
        translation = None
        direction = fit.direction
        if depth is not None:
            translation = _translation(fit.rotation, m0[inl], m1[inl], depth, k)
            if translation is not None:
                nt = float(np.linalg.norm(translation))
                direction = translation / nt if nt > 1e-12 else None
        roll, pitch_yaw, heading = swing_twist(fit.rotation)
        return FrameMotion(
            rotation=fit.rotation, roll_rad=roll, pitch_yaw_rad=pitch_yaw,
            heading_rad=heading, translation_mm=translation,
            advance_mm=None if translation is None else float(translation[2]),
            direction=direction, inliers=n_in, tracks=n_tracks, residual_px=residual,
            quality=self._quality(n_in, n_tracks, residual, b[keep][inl]))

    def _corners(self, gray: NDArray[np.uint8], valid: NDArray[np.uint8]
                 ) -> NDArray[np.float32] | None:
        """(N, 1, 2) corners to track from ``gray`` (OpenCV pixel coordinates), found
        on a half-size copy when ``detect_half``; None when too few."""
        s = self.settings
        if s.detect_half:
            small, mask = cv2.pyrDown(gray), cv2.resize(valid, (gray.shape[1] // 2,
                                                               gray.shape[0] // 2),
                                                        interpolation=cv2.INTER_NEAREST)
            found = cv2.goodFeaturesToTrack(small, s.max_features, s.feature_quality,
                                            s.min_distance_px / 2, mask=mask,
                                            blockSize=max(3, s.block_px // 2 | 1))
            if found is not None:
                found = found * 2.0 + 0.5
        else:
            found = cv2.goodFeaturesToTrack(gray, s.max_features, s.feature_quality,
                                            s.min_distance_px, mask=valid,
                                            blockSize=s.block_px)
        if found is None or len(found) < s.min_tracks:
            return None
        return np.asarray(found, dtype=np.float32).reshape(-1, 1, 2)

    def _normalized(self, uv: FloatArray) -> FloatArray:
        """(N, 2) OpenCV pixel coordinates (pixel centres at integers) -> (N, 2)
        undistorted normalized image coordinates."""
        k = self.intrinsics
        if k.has_distortion:
            k_cv = k.K - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
            out = cv2.undistortPoints(uv.reshape(-1, 1, 2), k_cv, np.asarray(k.distortion))
            return np.asarray(out, dtype=np.float64).reshape(-1, 2)
        return np.column_stack([(uv[:, 0] + 0.5 - k.cx) / k.fx,
                                (uv[:, 1] + 0.5 - k.cy) / k.fy])

    def _quality(self, n_in: int, n_tracks: int, residual: float, uv: FloatArray) -> float:
        s, k = self.settings, self.intrinsics
        count = min(1.0, n_in / s.good_inliers)
        ratio = n_in / max(n_tracks, 1)
        fit = 1.0 / (1.0 + residual / s.good_residual_px)
        d = uv - uv.mean(axis=0)
        sxx, syy, sxy = (d[:, 0] @ d[:, 0], d[:, 1] @ d[:, 1], d[:, 0] @ d[:, 1])
        det = max(sxx * syy - sxy * sxy, 0.0) / max(len(uv) - 1, 1) ** 2
        spread = min(1.0, float(np.sqrt(det)) / (0.08 * k.width * k.height))
        return float(np.clip(count * ratio * fit * spread, 0.0, 1.0) ** 0.5)


def estimate_frame_motion(previous: NDArray[np.uint8], current: NDArray[np.uint8],
                          intrinsics: Intrinsics, depth: NDArray[np.floating] | None = None,
                          settings: FrameMotionSettings | None = None) -> FrameMotion | None:
    """The motion from ``previous`` to ``current`` (RGB or grey uint8 frames of the
    camera's size; ``depth`` the current frame's z-depth, mm, optional); see
    :meth:`FrameMotionEstimator.update`."""
    est = FrameMotionEstimator(intrinsics, settings)
    est.update(previous)
    return est.update(current, depth)
