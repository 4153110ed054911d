"""Relative depth from a bronchoscopy frame.

Backends:
- ``shading`` (no weights): a bronchoscope's light sits at the camera, so the
  radiance of a Lambertian wall at distance d falls as cos(θ)/d². Ignoring the
  cosine (walls of a tube are seen at grazing angles that vary slowly), relative
  depth is ``1/sqrt(I_linear)``. Steps: undistort; take the red channel (mucosa
  is red: its red albedo varies least across vessels and mottling); undo the
  display gamma; divide by the scope's vignetting (cos⁴ of the ray angle, strength
  configurable); suppress specular highlights (pixels far above their smoothed
  neighbourhood are replaced by it); smooth; then depth = 1/sqrt(I) with I floored
  at a fraction of its robust maximum, which caps the depth of black lumens.
- ``onnx``: a model file that follows docs/model-card.md (breathvl.perception.onnx_models);
  the library ships one trained by ``make models`` (breathvl.perception.shipped).
- ``auto`` (the default): ``onnx`` when a model file (or ``shipped``) is configured, else
  ``shading``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import Intrinsics
from breathvl.io.optics import Vignetting
from breathvl.perception.base import DepthEstimator, DepthResponse, check_frame

SHADING_RESPONSE = DepthResponse(0.80, -0.32, 0.0)
"""The :class:`DepthResponse` of :class:`ShadingDepthEstimator`: about
d^0.80 · cos(incidence)^-0.32 (d = distance along the ray). The ideal
1/sqrt(cos/d²) = d · cos^-0.5 is bent by the scope's tone curve and the
estimator's smoothing; the exponents are a least-squares fit of log(estimate) on
log d and log cos (per-frame zero mean) over the clean frames of phantom cases 102
and 103 (residual 0.004 against a variance of 0.195, log units²). They hold for
the project's renderer; refit them on a hospital's scope (a few frames of a
phantom of known geometry) or use a learned depth model."""


@dataclass(frozen=True)
class ShadingSettings:
    """Parameters of the shading model.

    Attributes:
        gamma: display gamma of the video (2.2 for sRGB-like scopes).
        vignetting: 0 = none, 1 = full cos⁴ fall-off of the optics.
        highlight_ratio: a pixel brighter than this multiple of its smoothed
            neighbourhood is a specular highlight.
        smooth_px: Gaussian sigma of the smoothing, px at the frame's size.
        floor: intensities below this fraction of the 99th percentile are floored,
            so relative depth is at most 1/sqrt(floor) times the nearest wall's.
    """

    gamma: float = 2.2
    vignetting: float = 0.7
    highlight_ratio: float = 1.25
    smooth_px: float = 2.0
    floor: float = 0.002


class ShadingDepthEstimator:
    """Relative depth from the inverse-square fall-off of the scope's own light."""

    name = "shading"
    response = SHADING_RESPONSE
    undistorts = True

    def __init__(self, intrinsics: Intrinsics, settings: ShadingSettings | None = None,
                 vignetting: Vignetting | None = None,
                 vignetting_size: tuple[int, int] | None = None) -> None:
        """``vignetting``: a real scope's profile calibrated from its video
        (:class:`~breathvl.io.optics.Vignetting`, on frames of ``vignetting_size``
        (W, H), default the camera's), used instead of the cos⁴ model: it was
        measured on display values, so its linear gain is ``gain ** gamma``."""
        self.intrinsics = intrinsics
        self.settings = settings or ShadingSettings()
        if vignetting is None:
            self._vignette = intrinsics.vignetting(self.settings.vignetting)
        else:
            gain = vignetting.gain_map(intrinsics.width, intrinsics.height,
                                       reference=vignetting_size)
            self._vignette = np.power(gain, self.settings.gamma).astype(np.float32)
        self._undistort: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None
        if intrinsics.has_distortion:
            k = intrinsics.K
            self._undistort = cv2.initUndistortRectifyMap(  # type: ignore[assignment]
                k, np.asarray(intrinsics.distortion), None, k,
                (intrinsics.width, intrinsics.height), cv2.CV_32FC1)

    def estimate(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        """(H, W, 3) uint8 RGB -> (H, W) float32 relative z-depth (undistorted pinhole
        view, nearest wall about 1)."""
        k = self.intrinsics
        frame = check_frame(frame, k.width, k.height)
        s = self.settings
        if self._undistort is not None:
            frame = np.asarray(cv2.remap(frame, self._undistort[0], self._undistort[1],
                                         cv2.INTER_LINEAR), dtype=np.uint8)
        red = frame[..., 0].astype(np.float32) / 255.0
        lin = np.power(red, s.gamma) / self._vignette
        smooth = cv2.GaussianBlur(lin, (0, 0), 3.0 * s.smooth_px)
        lin = np.minimum(lin, s.highlight_ratio * smooth)
        lin = cv2.GaussianBlur(lin, (0, 0), s.smooth_px)
        ref = float(np.percentile(lin, 99.0))
        if ref <= 0:
            return np.full(lin.shape, 1.0 / np.sqrt(s.floor), dtype=np.float32)
        lin = np.maximum(lin / ref, s.floor)
        return (1.0 / np.sqrt(lin)).astype(np.float32)


def make_depth_estimator(backend: str, intrinsics: Intrinsics, model: str | Path | None = None,
                         providers: list[str] | None = None,
                         vignetting: Vignetting | None = None,
                         vignetting_size: tuple[int, int] | None = None) -> DepthEstimator:
    """The depth estimator named ``backend`` (``auto``, ``shading`` or ``onnx``; see
    :func:`breathvl.perception.shipped.resolve_depth` for which model ``auto`` and a
    model-less ``onnx`` take). A calibrated ``vignetting`` (on frames of
    ``vignetting_size``) replaces the shading model's cos⁴; a learned model takes the
    frame as it is."""
    from breathvl.perception.shipped import resolve_depth

    name, path = resolve_depth(backend, model)
    if name == "shading":
        return ShadingDepthEstimator(intrinsics, vignetting=vignetting,
                                     vignetting_size=vignetting_size)
    from breathvl.perception.onnx_models import OnnxDepthEstimator

    assert path is not None  # resolve_depth gives onnx only with a model file
    return OnnxDepthEstimator(path, providers=providers)  # type: ignore[no-any-return]
