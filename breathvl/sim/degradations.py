"""Degradations of synthetic frames, with the ground truth of which frames have them.

Kinds (the names written to ``labels.jsonl``):

* ``motion_blur``: the real motion between frames, integrated over the exposure
  time: every pixel is back-projected with the rendered depth and re-projected at
  the poses interpolated over the exposure; the frame is averaged along that flow.
  Labelled when the median blur length is at least ``blur_label_px``.
* ``bubbles``: clusters of drifting bubbles (bright rims, specular spots, refraction).
* ``fluid``: a translucent mucus/saline film over part of the view.
* ``overexposure`` / ``underexposure``: the exposure control lags behind the scene.
* ``wall_contact``: the tip is pressed against the wall (from the trajectory): the
  view is a defocused red-out of a few millimetres of mucosa.

A frame is too degraded to label (``has_gt: false``, as in the paper) when blur is
longer than ``severe_blur_px``, bubbles or fluid cover more than ``severe_cover`` of
the image, the frame is almost black or white, or the wall is closer than
``severe_contact_mm`` at the image centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter

from breathvl.geometry import Intrinsics, Pose
from breathvl.sim.trajectory import Episode, active_episode, draw_episodes

LEVELS = ("none", "default", "heavy")


@dataclass(frozen=True)
class DegradationPlan:
    """Which degradations happen when.

    Attributes:
        level: ``none``, ``default`` or ``heavy``.
        episodes: frame spans of bubbles, fluid, over/under-exposure, wall contact.
        blur_exposure: exposure time as a fraction of the frame interval (0 = no blur;
            default 0.3, about a 1/50 s shutter at 15 fps; heavy 0.9).
    """

    level: str
    episodes: list[Episode] = field(default_factory=list)
    blur_exposure: float = 0.0

    def active(self, kind: str, frame: int) -> Episode | None:
        return active_episode(self.of_kind(kind), frame)

    def of_kind(self, kind: str) -> list[Episode]:
        return [e for e in self.episodes if e.kind == kind]


def plan_degradations(level: str, frames: int, fps: float, seed: int) -> DegradationPlan:
    """Draw the episodes of a case (rates per minute of video scale with ``level``)."""
    if level not in LEVELS:
        raise ValueError(f"degradations must be one of {', '.join(LEVELS)}, got {level!r}")
    if level == "none":
        return DegradationPlan(level)
    k = 1.0 if level == "default" else 3.0
    rng = np.random.default_rng(seed + 7_919)
    eps: list[Episode] = []
    eps += draw_episodes(rng, frames, fps, 3.0 * k, (0.6, 2.5), "bubbles")
    eps += draw_episodes(rng, frames, fps, 2.0 * k, (0.6, 2.0), "fluid")
    eps += draw_episodes(rng, frames, fps, 2.0 * k, (0.4, 1.5), "overexposure")
    eps += draw_episodes(rng, frames, fps, 2.0 * k, (0.4, 1.5), "underexposure")
    eps += draw_episodes(rng, frames, fps, 1.5 * k, (0.4, 1.2), "wall_contact")
    return DegradationPlan(level, sorted(eps, key=lambda e: e.start),
                           blur_exposure=0.3 if level == "default" else 0.9)


@dataclass
class FrameDegradation:
    """What was done to one frame."""

    kinds: list[str]
    severe: bool
    blur_px: float = 0.0
    cover: float = 0.0


class Degrader:
    """Applies a plan to rendered frames, one frame at a time, in order."""

    def __init__(self, plan: DegradationPlan, intrinsics: Intrinsics, seed: int,
                 blur_label_px: float = 3.0, severe_blur_px: float = 18.0,
                 severe_cover: float = 0.5, severe_contact_mm: float = 2.5) -> None:
        self.plan = plan
        self.k = intrinsics
        self.rng = np.random.default_rng(seed + 104_729)
        self.blur_label_px = blur_label_px
        self.severe_blur_px = severe_blur_px
        self.severe_cover = severe_cover
        self.severe_contact_mm = severe_contact_mm
        h, w = intrinsics.height, intrinsics.width
        self._yy, self._xx = np.mgrid[0:h, 0:w].astype(np.float32)
        self._bubbles: dict[int, list[tuple[float, ...]]] = {}
        self._fluid: dict[int, NDArray[np.float32]] = {}

    def exposure_factor(self, frame: int) -> float:
        """Multiplier of the auto-exposure gain for ``frame`` (1 = nominal)."""
        for kind, lo, hi in (("overexposure", 3.0, 7.0), ("underexposure", 0.06, 0.25)):
            e = self.plan.active(kind, frame)
            if e is not None:
                r = np.random.default_rng(e.start * 31 + len(kind))
                peak = float(r.uniform(lo, hi))
                ramp = np.sin(np.pi * (frame - e.start + 0.5) / (e.end - e.start)) ** 0.5
                return float(np.exp(np.log(peak) * ramp))
        return 1.0

    # -- individual effects -------------------------------------------------------------
    def _motion_blur(self, rgb: NDArray[np.uint8], depth: NDArray[np.float32], pose: Pose,
                     prev: Pose | None) -> tuple[NDArray[np.uint8], float]:
        if prev is None or self.plan.blur_exposure <= 0:
            return rgb, 0.0
        k = self.k
        hit = depth > 0
        z = np.where(hit, depth, np.median(depth[hit]) if hit.any() else 10.0)
        x = (self._xx + 0.5 - k.cx) / k.fx * z
        y = (self._yy + 0.5 - k.cy) / k.fy * z
        world = pose.camera_to_world(np.stack([x, y, z], axis=-1).reshape(-1, 3))
        # pose at the start of the exposure: interpolate toward the previous frame
        a = self.plan.blur_exposure
        start = Pose.from_matrix(_interpolate(pose.matrix, prev.matrix, a))
        uv, _ = k.project(start.world_to_camera(world))
        flow = (uv.reshape(k.height, k.width, 2)
                - np.stack([self._xx + 0.5, self._yy + 0.5], axis=-1))
        length = float(np.median(np.linalg.norm(flow, axis=-1)))
        if length < 0.75:
            return rgb, length
        n = int(np.clip(np.ceil(length), 3, 24))
        acc = np.zeros(rgb.shape, dtype=np.float32)
        for i in range(n):
            s = i / (n - 1)
            mx = (self._xx + s * flow[..., 0]).astype(np.float32)
            my = (self._yy + s * flow[..., 1]).astype(np.float32)
            acc += cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return np.clip(acc / n + 0.5, 0, 255).astype(np.uint8), length

    def _bubble_layer(self, e: Episode, frame: int, rgb: NDArray[np.uint8]
                      ) -> tuple[NDArray[np.uint8], float]:
        h, w = rgb.shape[:2]
        if e.start not in self._bubbles:
            r = self.rng
            n = int(r.integers(3, 14))
            cx, cy = r.uniform(0.15, 0.85) * w, r.uniform(0.15, 0.85) * h
            spread = r.uniform(0.1, 0.35) * min(h, w)
            self._bubbles[e.start] = [
                (cx + r.normal() * spread, cy + r.normal() * spread,
                 r.uniform(0.02, 0.14) * min(h, w), r.normal() * 0.4, r.normal() * 0.4)
                for _ in range(n)]
        out = rgb.astype(np.float32) / 255.0
        covered = np.zeros((h, w), dtype=bool)
        age = frame - e.start
        for bx, by, br, vx, vy in self._bubbles[e.start]:
            cx, cy = bx + vx * age, by + vy * age
            d = np.sqrt((self._xx + 0.5 - cx) ** 2 + (self._yy + 0.5 - cy) ** 2) / br
            inside = d < 1.0
            if not inside.any():
                continue
            covered |= inside
            # refraction: magnified, brighter content; bright rim; a specular spot
            mx = (cx + (self._xx + 0.5 - cx) * 0.6).astype(np.float32)
            my = (cy + (self._yy + 0.5 - cy) * 0.6).astype(np.float32)
            refr = cv2.remap(out, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            rim = np.exp(-((d - 0.92) / 0.06) ** 2)[..., None]
            spot = np.exp(-(((self._xx - cx + 0.35 * br) ** 2 + (self._yy - cy + 0.35 * br) ** 2)
                            / (0.12 * br) ** 2))[..., None]
            body = np.where(inside[..., None], 0.55 * out + 0.45 * np.minimum(refr * 1.3, 1), out)
            out = np.clip(body + 0.7 * rim + 0.9 * spot, 0.0, 1.0)
        return (out * 255 + 0.5).astype(np.uint8), float(covered.mean())

    def _fluid_layer(self, e: Episode, frame: int, rgb: NDArray[np.uint8]
                     ) -> tuple[NDArray[np.uint8], float]:
        h, w = rgb.shape[:2]
        if e.start not in self._fluid:
            noise = gaussian_filter(self.rng.normal(size=(h * 2, w * 2)), 0.08 * min(h, w) * 2,
                                    mode="wrap")
            self._fluid[e.start] = (noise / noise.std()).astype(np.float32)
        field = self._fluid[e.start]
        age = frame - e.start
        dy = int(age * 0.8) % h
        f = field[dy:dy + h, :w]
        # the film grows in, then clears
        phase = np.sin(np.pi * (age + 0.5) / max(e.end - e.start, 1))
        mask = np.clip((f - (1.2 - 1.4 * phase)) * 2.0, 0.0, 1.0)[..., None]
        img = rgb.astype(np.float32) / 255.0
        blurred = cv2.GaussianBlur(img, (0, 0), 3.0)
        film = np.array([0.92, 0.86, 0.70], dtype=np.float32)
        out = img * (1 - mask) + mask * (0.45 * blurred + 0.55 * film * blurred.mean() * 1.6)
        return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8), float((mask > 0.3).mean())

    def _contact(self, rgb: NDArray[np.uint8], depth: NDArray[np.float32]
                 ) -> tuple[NDArray[np.uint8], float]:
        h, w = depth.shape
        c = depth[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
        centre = float(np.median(c[c > 0])) if (c > 0).any() else 0.0
        if centre <= 0 or centre >= 4.0:
            return rgb, centre
        # out of focus and red-out: a scope focuses from about 3 mm
        strength = float(np.clip((4.0 - centre) / 3.0, 0.0, 1.0))
        img: np.ndarray = cv2.GaussianBlur(rgb.astype(np.float32) / 255.0, (0, 0),
                                           0.5 + 5.0 * strength)
        red = np.array([0.85, 0.32, 0.25], dtype=np.float32) * (0.5 + 0.5 * img.mean())
        out = img * (1 - 0.6 * strength) + 0.6 * strength * red
        return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8), centre

    def apply(self, frame: int, rgb: NDArray[np.uint8], depth: NDArray[np.float32],
              pose: Pose, prev_pose: Pose | None) -> tuple[NDArray[np.uint8], FrameDegradation]:
        """Degrade a rendered frame (after exposure) and say how."""
        kinds: list[str] = []
        severe = False
        if self.plan.level == "none":
            return rgb, FrameDegradation([], False)
        rgb, blur = self._motion_blur(rgb, depth, pose, prev_pose)
        if blur >= self.blur_label_px:
            kinds.append("motion_blur")
            severe |= blur >= self.severe_blur_px
        rgb, centre = self._contact(rgb, depth)
        if 0 < centre < 4.0:
            kinds.append("wall_contact")
            severe |= centre < self.severe_contact_mm
        cover = 0.0
        for kind, layer in (("bubbles", self._bubble_layer), ("fluid", self._fluid_layer)):
            e = self.plan.active(kind, frame)
            if e is not None:
                rgb, c = layer(e, frame, rgb)
                if c > 0.01:
                    kinds.append(kind)
                cover = max(cover, c)
        severe |= cover > self.severe_cover
        for kind in ("overexposure", "underexposure"):
            if self.plan.active(kind, frame) is not None:
                kinds.append(kind)
        mean = float(rgb.mean()) / 255.0
        severe |= mean < 0.05 or mean > 0.93
        return rgb, FrameDegradation(kinds, bool(severe), blur, cover)


def _interpolate(a: NDArray[np.float64], b: NDArray[np.float64], s: float) -> NDArray[np.float64]:
    """Pose matrix a moved a fraction ``s`` toward b (slerp rotation, lerp position)."""
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]]))
    m = np.eye(4)
    m[:3, :3] = Slerp([0.0, 1.0], rots)([s]).as_matrix()[0]
    m[:3, 3] = (1 - s) * a[:3, 3] + s * b[:3, 3]
    return m
