"""The public types of the frame-to-frame motion (:mod:`breathvl.perception.frame_motion`):
the result (:class:`FrameMotion`), the settings (:class:`FrameMotionSettings`) and
the split of a relative rotation into roll, pitch and yaw (:func:`swing_twist`).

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

Angles are in radians, residuals in px of the camera's image; the fitted models
(:data:`MODELS`) are described in :mod:`breathvl.perception.motion_fits`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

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
        model: ``radial``, ``rotation``, ``similarity`` or ``essential``
            (:mod:`breathvl.perception.motion_fits`).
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
