"""The geometric fits of the frame-to-frame motion (:mod:`breathvl.perception.frame_motion`):
a camera rotation (and for ``essential`` a translation direction) from the tracks
of one pair of frames, robust to bad tracks (RANSAC), and the translation from a
depth map.

Inputs are the tracks in undistorted normalized image coordinates, ``m0`` (N, 2) in
the previous frame k-1 and ``m1`` (N, 2) in the current frame k, and the focal
length ``f`` in px (errors and thresholds are in px). The fitted rotation is
``R_rel = R_{k-1}^T R_k`` (conventions: :mod:`breathvl.perception.frame_motion_types`);
the translation is camera k's centre in camera k-1 coordinates, in the depth map's
units (mm).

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

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import Intrinsics
from breathvl.perception.frame_motion_types import FloatArray, FrameMotionSettings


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
