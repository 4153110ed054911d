"""Camera motion between consecutive frames, read from the wall's texture alone.

Vessels, folds and cartilage rings turn with the scope's roll and stream past with
its advance. Corners of the previous frame are tracked into the current one with
pyramidal Lucas-Kanade on the frame divided by its own blurred copy (the texture
without the shading of the lumen, which does not turn with the roll); a
forward-backward check drops the bad tracks, and saturated and dark pixels
(specular highlights, the black lumen) are masked. A camera rotation is fitted to
the tracks with RANSAC.

The conventions of the result (the rotation ``R_rel = R_{k-1}^T R_k``, roll, pitch
and yaw, the translation in mm) and the settings are in
:mod:`breathvl.perception.frame_motion_types`; the fitted models (``radial``, the
default, ``rotation``, ``similarity``, ``essential``) in
:mod:`breathvl.perception.motion_fits`. The public names of the types module are
importable from here too.

docs/frame-motion.md has the measured comparison.
"""

from __future__ import annotations

import base64
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics
from breathvl.perception.frame_motion_types import (
    MODELS,
    FloatArray,
    FrameMotion,
    FrameMotionSettings,
    swing_twist,
)
from breathvl.perception.motion_fits import _FITS, _translation

__all__ = ["MODELS", "FrameMotion", "FrameMotionEstimator", "FrameMotionSettings",
           "estimate_frame_motion", "swing_twist"]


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
