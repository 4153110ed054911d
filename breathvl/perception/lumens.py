"""Lumens: the dark regions of a bronchoscopy frame are the airways ahead (no weights).

The scope carries its own light, so brightness falls off with distance: the wall
nearby is bright and the openings of the branches ahead are dark, darker the deeper
they go. :class:`LumenDetector` finds them as a hierarchy of dark regions and tracks
them over frames; :func:`breathvl.perception.lumen_naming.assign_branches` names
them after the airway tree's branches, which makes them landmarks for the
registration.

Pixels: frame pixels, origin at the top-left pixel's corner (pixel (i, j) has its
centre at x = j + 0.5, y = i + 0.5).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from breathvl.io.optics import ScopeOptics, flat_field
from breathvl.perception.base import check_frame

DEFAULT_LEVELS: tuple[float, ...] = (0.60, 0.45, 0.30, 0.20, 0.10)
#: ``min_darkness`` of :meth:`LumenDetector.for_scope` (a real scope's openings).
REAL_SCOPE_MIN_DARKNESS = 0.5
#: ``robust_percentile`` of :meth:`LumenDetector.for_scope` (the wall, not the highlights).
REAL_SCOPE_ROBUST_PERCENTILE = 80.0
#: ``max_darkness_gap`` of :meth:`LumenDetector.for_scope`.
REAL_SCOPE_MAX_DARKNESS_GAP = 0.12
#: ``corner_fraction`` of :meth:`LumenDetector.for_scope`.
REAL_SCOPE_CORNER_FRACTION = 0.08
#: ``levels`` of :meth:`LumenDetector.for_scope`: a geometric ladder, each level 0.75 of
#: the one above, from 0.60 down to 0.06 (nine levels).
REAL_SCOPE_LEVELS: tuple[float, ...] = tuple(0.60 * 0.75 ** k for k in range(9))
#: ``min_persistence`` of :meth:`LumenDetector.for_scope`.
REAL_SCOPE_MIN_PERSISTENCE = 2


@dataclass(frozen=True)
class Lumen:
    """A lumen (the opening of an airway ahead) found in a frame.

    Attributes:
        track_id: identifier, stable over frames while the lumen is tracked.
        x, y: centre, frame pixels, corner origin: the centroid of the lumen's
            deepest (darkest) region before it splits, i.e. its far end.
        area: px², area of the lumen's outermost dark region (its apparent size).
        level: depth in the lumen hierarchy: 0 = a top dark region, 1 = a darker
            region nested in a level-0 lumen that splits (a bifurcation), ...
        parent_id: track id of the enclosing lumen, None at level 0.
        darkness: mean darkness of the outermost region, in [0, 1] (1 - intensity
            normalized by the frame's robust maximum).
        age: number of frames this track has been detected in, this one included.
    """

    track_id: int
    x: float
    y: float
    area: float
    level: int
    parent_id: int | None
    darkness: float
    age: int


@dataclass(frozen=True)
class _Raw:
    x: float
    y: float
    area: float
    level: int
    parent: int | None  # index into the frame's raw list
    darkness: float


@dataclass(frozen=True)
class _Level:
    """The dark regions of one threshold level, indexed by component label (0 = none).

    ``cx``, ``cy``: centroids in working-image pixels, corner origin; ``parent``: label
    of the enclosing region at the level above."""

    kept: NDArray[np.bool_]
    compact: NDArray[np.bool_]
    area: NDArray[np.float64]
    cx: NDArray[np.float64]
    cy: NDArray[np.float64]
    parent: NDArray[np.int64]
    mean_dark: NDArray[np.float64]


@dataclass
class _Track:
    track_id: int
    x: float
    y: float
    age: int = 1
    missed: int = 0


class LumenDetector:
    """Hierarchical multi-threshold lumen detector with frame-to-frame tracking.

    Per frame:

    1. Intensity = the red channel. Airway mucosa is red: the vessel network and the
       mottled texture modulate green and blue much more than red, so red follows
       the illumination (distance to the wall) with the least texture, and the
       lumens stand out by their distance alone.
    2. A grey opening (elliptic kernel of ``opening_fraction`` of the frame's shorter
       side, 7 px at 200 px) removes bright structures thinner than the kernel:
       specular highlights and the thin bright rings of bubbles. It does not move
       the dark regions. A Gaussian blur (σ = ``blur_fraction`` of the shorter side)
       removes noise.
    3. Normalization by a robust maximum (the ``robust_percentile`` of the blurred
       image) makes the thresholds independent of the auto exposure.
    4. The normalized intensity is thresholded at each of ``levels`` (decreasing:
       darker and darker regions; these are nested) and split into 8-connected
       components of at least ``min_area_fraction`` of the frame. With
       ``fill_holes`` a region's holes are filled first: a dark ring around a
       brighter far wall (a short branch whose next carina is lit) is one lumen.
       Below the first level, a region must also be compact (solidity, area over
       convex-hull area, at least ``min_solidity``): the dark crescents along a
       lumen's rim are not lumens; darker regions inside a rejected one are ignored.
    5. Containment tree: every region at a darker level lies in exactly one region
       of the level above. A region with one darker region inside is the same lumen
       seen deeper (the chain is collapsed, its centre is the deepest centroid: the
       lumen's far end); a region with two or more disjoint darker regions is a
       bifurcation and those are its child lumens (``level`` + 1).

    The default ``levels`` (60, 45, 30, 20, 10 % of the robust maximum) are higher
    than a real scope's nearly black lumens need: in the simulated cases the
    openings ahead sit at 25-45 % of the wall's red, and starting at 35 % found 44 %
    of the ground-truth landmarks of a 300-frame case against 78 % with these.
    Frames whose robust maximum is below ``min_brightness`` (0-255) are too dark to
    tell lumens from walls and give no lumens.

    Frames larger than ``working_size`` (longer side, px) are reduced first
    (cv2.INTER_AREA) for speed; positions and areas are reported in frame pixels.

    ``pass_through``: a region rejected as not compact still holds the lumens inside
    it (on a real scope the upper levels merge an opening with the vignetted edge
    and the shading into one large irregular region; the compact opening lies
    deeper). ``min_darkness``: a top-level region lighter than this (its mean
    darkness) is not an opening; the regions inside it are looked at instead. Both
    are off by default (the rendered cases' openings are shallow: at 25-45 % of the
    wall's red, ``min_darkness`` 0.5 lost a quarter of the lumens matched to
    ground-truth landmarks on phantom 101); :meth:`for_scope` turns them on for a
    real scope, with two more tests on the lumens that have no child lumen (the
    openings): ``max_darkness_gap``, one lighter than the frame's darkest opening by
    more than this (darkness, [0, 1]) is wall shading (a fold, a receding wall), not
    an opening; ``corner_fraction``, one whose centre lies within this fraction of
    the frame's shorter side of a frame corner is the vignetted corner (the corners
    are the farthest from the optical axis, where vignetting is strongest and its
    estimate from the video is weakest); an opening that really ends in a corner is
    lost. After these, a lumen left with one child lumen is that child (as a chain
    of nested regions is), and one left with none is dropped.

    ``min_persistence`` (levels, default 1: off): where a region splits, a child
    region that does not reach ``min_persistence`` levels (itself and the darker
    regions inside it) is a shallow dip (the dark crescent along a lumen's rim, a
    fold beside an opening), not a branch; the split is decided on the children that
    do (if none does, the most persistent one). With a geometric ladder of ``levels``
    this is a test on contrast: with levels 0.75 apart, a branch of persistence 2 is
    at least 1/0.75 times darker than where it parts from its sibling.

    With the scope's ``optics`` (:class:`~breathvl.perception.optics.ScopeOptics`,
    defined on frames of ``optics_size`` (W, H) px; frames of another size get its
    maps resized), the red channel is divided by the vignetting profile first (the
    edge of a real scope's image is darker than its centre: unflattened, its corners
    pass for openings), and pixels outside the field of view are ignored: they count
    as bright, and the robust maximum is taken over the field of view alone.

    Tracking: the lumens of a frame are matched to the tracks of the previous frames
    by centroid distance (Hungarian assignment, ``scipy.optimize.
    linear_sum_assignment``), gated at ``gate_fraction`` of the shorter side;
    unmatched lumens start new tracks; a track unseen for more than ``max_missed``
    frames is dropped.
    """

    def __init__(self, min_area_fraction: float = 0.0015,
                 levels: Sequence[float] = DEFAULT_LEVELS,
                 blur_fraction: float = 0.01, opening_fraction: float = 0.035,
                 robust_percentile: float = 99.0, gate_fraction: float = 0.12,
                 max_missed: int = 3, working_size: int = 256, fill_holes: bool = True,
                 min_solidity: float = 0.75, min_brightness: int = 20,
                 pass_through: bool = False, min_darkness: float = 0.0,
                 max_darkness_gap: float | None = None, corner_fraction: float = 0.0,
                 min_persistence: int = 1, optics: ScopeOptics | None = None,
                 optics_size: tuple[int, int] | None = None) -> None:
        lv = [float(v) for v in levels]
        if not lv or any(not 0.0 < v < 1.0 for v in lv) or any(
                b >= a for a, b in zip(lv, lv[1:], strict=False)):
            raise ValueError(f"levels must be strictly decreasing fractions in (0, 1), got {lv}")
        if not 0.0 < min_area_fraction < 1.0:
            raise ValueError(f"min_area_fraction must be in (0, 1), got {min_area_fraction}")
        if not 50.0 <= robust_percentile <= 100.0:
            raise ValueError(f"robust_percentile must be in [50, 100], got {robust_percentile}")
        self.levels = tuple(lv)
        self.min_area_fraction = float(min_area_fraction)
        self.blur_fraction = float(blur_fraction)
        self.opening_fraction = float(opening_fraction)
        self.robust_percentile = float(robust_percentile)
        self.gate_fraction = float(gate_fraction)
        self.max_missed = int(max_missed)
        self.working_size = int(working_size)
        self.fill_holes = bool(fill_holes)
        self.min_solidity = float(min_solidity)
        self.min_brightness = int(min_brightness)
        self.pass_through = bool(pass_through)
        if not 0.0 <= min_darkness < 1.0:
            raise ValueError(f"min_darkness must be in [0, 1), got {min_darkness}")
        self.min_darkness = float(min_darkness)
        if max_darkness_gap is not None and not 0.0 < max_darkness_gap < 1.0:
            raise ValueError(f"max_darkness_gap must be in (0, 1) or None, got {max_darkness_gap}")
        self.max_darkness_gap = None if max_darkness_gap is None else float(max_darkness_gap)
        if not 0.0 <= corner_fraction < 0.5:
            raise ValueError(f"corner_fraction must be in [0, 0.5), got {corner_fraction}")
        self.corner_fraction = float(corner_fraction)
        if min_persistence < 1:
            raise ValueError(f"min_persistence must be at least 1 level, got {min_persistence}")
        self.min_persistence = int(min_persistence)
        self._tracks: list[_Track] = []
        self._next_id = 1
        self._kernels: dict[int, NDArray[np.uint8]] = {}
        if optics is not None and optics_size is None:
            raise ValueError("optics need optics_size, the (width, height) they describe")
        self.optics = optics
        self.optics_size = optics_size
        self._optics_maps: dict[tuple[int, int],
                                tuple[NDArray[np.float32] | None, NDArray[np.bool_]]] = {}

    @classmethod
    def for_scope(cls, optics: ScopeOptics, optics_size: tuple[int, int]) -> LumenDetector:
        """The detector for a real scope whose ``optics`` were calibrated on frames of
        ``optics_size`` (W, H): the flat field and field of view of the optics, and
        the real-scope priors:

        - ``pass_through``;
        - ``min_darkness`` 0.5: a real scope's openings are nearly black (the
          openings labelled by hand on the SDU phantom videos have a mean darkness of
          0.52 or more, the vignetted corners that passed for openings 0.41-0.48);
        - the robust maximum at the 80th percentile instead of the 99th: a real scope
          over-exposes, and the 99th percentile is the clipped highlight, not the
          wall, so every threshold sat too high;
        - ``max_darkness_gap`` 0.12 and ``corner_fraction`` 0.08, chosen on the first
          label set: the openings labelled there are within 0.10 of their frame's
          darkest one, most remaining false lumens 0.11-0.32 lighter or in a corner;
        - ``levels`` a geometric ladder from 0.60 down to 0.06, each level 0.75 of the
          one above, with ``min_persistence`` 2, chosen on the first two label sets:
          a real scope's openings go nearly black, and two of them inside one dark
          region part only below the default's deepest level (0.10); the finer
          ladder parts them, and the persistence keeps it from splitting off
          shallow dips.

        Measured in bench/real_lumens.py and docs/real-scopes.md."""
        return cls(pass_through=True, levels=REAL_SCOPE_LEVELS,
                   min_persistence=REAL_SCOPE_MIN_PERSISTENCE,
                   min_darkness=REAL_SCOPE_MIN_DARKNESS,
                   robust_percentile=REAL_SCOPE_ROBUST_PERCENTILE,
                   max_darkness_gap=REAL_SCOPE_MAX_DARKNESS_GAP,
                   corner_fraction=REAL_SCOPE_CORNER_FRACTION, optics=optics,
                   optics_size=optics_size)

    def reset(self) -> None:
        """Forget every track (a new video, or after a cut); ids start again at 1."""
        self._tracks = []
        self._next_id = 1

    def track_state(self) -> dict[str, Any]:
        """The tracks, JSON-ready (:meth:`restore_tracks` takes them back): per track
        ``[track_id, x, y, age, missed]`` (frame px), and the next id."""
        return {"next_id": self._next_id,
                "tracks": [[t.track_id, t.x, t.y, t.age, t.missed] for t in self._tracks]}

    def restore_tracks(self, state: dict[str, Any]) -> None:
        """Take back what :meth:`track_state` returned (KeyError/ValueError when
        malformed)."""
        tracks = [_Track(track_id=int(i), x=float(x), y=float(y), age=int(a), missed=int(m))
                  for i, x, y, a, m in state["tracks"]]
        self._tracks = tracks
        self._next_id = int(state["next_id"])

    # -- single frame ---------------------------------------------------------------

    def _maps(self, h: int, w: int
              ) -> tuple[NDArray[np.float32] | None, NDArray[np.bool_]] | None:
        """Vignetting gain (or None) and field-of-view mask for (h, w) frames."""
        if self.optics is None or self.optics_size is None:
            return None
        maps = self._optics_maps.get((h, w))
        if maps is None:
            ow, oh = self.optics_size
            gain = (self.optics.vignetting.gain_map(w, h, reference=(ow, oh))
                    if self.optics.vignetting is not None else None)
            inside = self.optics.fov_mask(ow, oh)
            if (ow, oh) != (w, h):
                inside = np.asarray(cv2.resize(inside.astype(np.uint8), (w, h),
                                               interpolation=cv2.INTER_NEAREST) > 0)
            maps = (gain, inside)
            self._optics_maps[(h, w)] = maps
        return maps

    def _intensity(self, frame: NDArray[np.uint8]
                   ) -> tuple[NDArray[np.uint8], tuple[float, float], NDArray[np.bool_] | None]:
        """Opened, blurred red channel at working size, the frame px per working px
        along x and y, and the field of view at working size (None: everywhere)."""
        h, w = frame.shape[:2]
        red = np.ascontiguousarray(frame[..., 0])
        maps = self._maps(h, w)
        inside: NDArray[np.bool_] | None = None
        if maps is not None:
            gain, inside = maps
            red = flat_field(red, gain) if gain is not None else red.copy()
            red[~inside] = 255
        scale = (1.0, 1.0)
        if max(h, w) > self.working_size:
            f = max(h, w) / self.working_size
            size = (max(1, round(w / f)), max(1, round(h / f)))
            red = np.asarray(cv2.resize(red, size, interpolation=cv2.INTER_AREA), np.uint8)
            scale = (w / size[0], h / size[1])
            if inside is not None:
                inside = np.asarray(cv2.resize(inside.astype(np.uint8), size,
                                               interpolation=cv2.INTER_NEAREST) > 0)
        short = min(red.shape)
        k = max(3, 2 * int(self.opening_fraction * short / 2) + 1)  # odd, px
        kernel = self._kernels.get(k)
        if kernel is None:
            kernel = np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)), np.uint8)
            self._kernels[k] = kernel
        img = np.asarray(cv2.morphologyEx(red, cv2.MORPH_OPEN, kernel), np.uint8)
        sigma = self.blur_fraction * short
        if sigma > 0.3:
            img = np.asarray(cv2.GaussianBlur(img, (0, 0), sigma), np.uint8)
        if inside is not None:
            img[~inside] = 255  # the blur must not bring the outside's edge in
        return img, scale, inside

    def detect_regions(self, frame: NDArray[np.uint8]) -> list[Lumen]:
        """Lumens of one frame, without tracking: ``track_id`` is the index in the
        returned list, ``parent_id`` the parent's index, ``age`` 0. Parents come
        before their children. Raises BadFrame."""
        raws = self._regions(check_frame(frame))
        return [Lumen(track_id=i, x=r.x, y=r.y, area=r.area, level=r.level,
                      parent_id=r.parent, darkness=r.darkness, age=0)
                for i, r in enumerate(raws)]

    def _regions(self, frame: NDArray[np.uint8]) -> list[_Raw]:
        img, (sx, sy), inside = self._intensity(frame)
        hist = np.bincount(img.ravel() if inside is None else img[inside], minlength=256)
        cdf = np.cumsum(hist)
        top = int(np.searchsorted(cdf, self.robust_percentile / 100.0 * cdf[-1]))
        if top < self.min_brightness:  # nearly black: nothing to tell lumens from walls
            return []
        robust_max = float(top)
        flat_dark = 1.0 - np.minimum(np.arange(256, dtype=np.float64) / robust_max, 1.0)
        dark = flat_dark[img]
        min_area = self.min_area_fraction * img.size

        h, w = img.shape
        dark_flat = dark.ravel()
        mask_prev: NDArray[np.uint8] | None = None
        labels_prev: NDArray[np.int32] | None = None
        per_level: list[_Level] = []
        for level in self.levels:
            mask = (img < level * robust_max).view(np.uint8)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if not contours:
                break
            if self.fill_holes:  # a dark ring around a brighter far wall is one lumen
                mask = np.zeros_like(mask)
                cv2.drawContours(mask, contours, -1, 1, cv2.FILLED)
                if mask_prev is not None:
                    mask &= mask_prev  # keep the levels nested despite rasterization
            n, lab_img = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
            labels: NDArray[np.int32] = np.asarray(lab_img, np.int32)
            flat = labels.ravel()
            idx = np.flatnonzero(flat)
            lab_of = flat[idx]
            area = np.bincount(lab_of, minlength=n).astype(np.float64)
            safe = np.maximum(area, 1.0)
            cx = np.bincount(lab_of, weights=(idx % w).astype(np.float64), minlength=n) / safe + 0.5
            cy = np.bincount(lab_of, weights=(idx // w).astype(np.float64), minlength=n) / safe + 0.5
            mean_dark = np.bincount(lab_of, weights=dark_flat[idx], minlength=n) / safe
            kept = area >= min_area
            kept[0] = False
            compact = np.ones(n, dtype=bool)
            if labels_prev is not None and self.min_solidity > 0:
                for c in contours:  # one outer contour per component
                    x0, y0 = c[0, 0]
                    cl = int(labels[y0, x0])
                    if kept[cl] and _solidity(np.asarray(c), area[cl]) < self.min_solidity:
                        compact[cl] = False
                        kept[cl] = self.pass_through
            if not kept.any():
                break
            parent = np.zeros(n, dtype=np.int64)
            if labels_prev is not None:
                parent[lab_of] = labels_prev.ravel()[idx]
            per_level.append(_Level(kept, compact, area, cx, cy, parent, mean_dark))
            labels_prev, mask_prev = labels, mask

        if not per_level:
            return []
        children: list[dict[int, list[int]]] = [dict() for _ in per_level]
        for k in range(1, len(per_level)):
            lv = per_level[k]
            for c_lab in np.flatnonzero(lv.kept):
                children[k - 1].setdefault(int(lv.parent[c_lab]), []).append(int(c_lab))

        raws: list[_Raw] = []

        def kids(k: int, lab: int) -> list[tuple[int, int]]:
            """The compact regions right inside (k, lab), passing through non-compact
            ones (kept only with ``pass_through``)."""
            out: list[tuple[int, int]] = []
            for c in children[k].get(lab, []):
                if per_level[k + 1].compact[c]:
                    out.append((k + 1, c))
                else:
                    out.extend(kids(k + 1, c))
            return out

        persists: dict[tuple[int, int], int] = {}

        def levels_below(k: int, lab: int) -> int:
            """Levels the region (k, lab) spans, itself and its darkest descendants."""
            key = (k, lab)
            if key not in persists:
                persists[key] = 1 + max((levels_below(k + 1, c)
                                         for c in children[k].get(lab, [])), default=0)
            return persists[key]

        def lumen_kids(k: int, lab: int) -> list[tuple[int, int]]:
            """:func:`kids`, less those of a split that do not persist for
            ``min_persistence`` levels (a shallow dip beside a deeper opening)."""
            ch = kids(k, lab)
            if len(ch) < 2 or self.min_persistence <= 1:
                return ch
            deep = [c for c in ch if levels_below(*c) >= self.min_persistence]
            return deep or [max(ch, key=lambda c: levels_below(*c))]

        def emit(k: int, lab: int, depth: int, parent_idx: int | None) -> None:
            top_k, top_lab = k, lab
            while True:
                ch = lumen_kids(k, lab)
                if len(ch) != 1:
                    break
                k, lab = ch[0]
            deep, top = per_level[k], per_level[top_k]
            raws.append(_Raw(x=float(deep.cx[lab] * sx), y=float(deep.cy[lab] * sy),
                             area=float(top.area[top_lab] * sx * sy), level=depth,
                             parent=parent_idx, darkness=float(top.mean_dark[top_lab])))
            idx = len(raws) - 1
            if len(ch) >= 2:
                for kk, c in ch:
                    emit(kk, c, depth + 1, idx)

        def root(k: int, lab: int) -> None:
            if per_level[k].mean_dark[lab] >= self.min_darkness:
                emit(k, lab, 0, None)
                return
            for kk, c in kids(k, lab):
                root(kk, c)  # too light for an opening: look inside

        for r0 in np.flatnonzero(per_level[0].kept):
            root(0, int(r0))
        if self.max_darkness_gap is None and self.corner_fraction <= 0:
            return raws
        return _prune_openings(raws, self._false_openings(raws, frame.shape[1], frame.shape[0]))

    def _false_openings(self, raws: list[_Raw], w: int, h: int) -> set[int]:
        """Indices of the childless lumens that ``max_darkness_gap`` or
        ``corner_fraction`` rejects (``w``, ``h``: frame px)."""
        parents = {r.parent for r in raws if r.parent is not None}
        leaves = [i for i in range(len(raws)) if i not in parents]
        if not leaves:
            return set()
        darkest = max(raws[i].darkness for i in leaves)
        corner = self.corner_fraction * min(w, h)
        out: set[int] = set()
        for i in leaves:
            r = raws[i]
            if self.max_darkness_gap is not None and r.darkness < darkest - self.max_darkness_gap:
                out.add(i)
            elif corner > 0 and min(r.x, w - r.x) ** 2 + min(r.y, h - r.y) ** 2 < corner ** 2:
                out.add(i)
        return out

    # -- tracking -------------------------------------------------------------------

    def detect(self, frame: NDArray[np.uint8]) -> list[Lumen]:
        """Lumens of the (H, W, 3) uint8 RGB frame, tracked over the previous frames.

        Returns one Lumen per region found (parents before their children), with
        ``track_id`` stable over frames, ``age`` counting the frames it was seen in.
        Raises BadFrame.
        """
        frame = check_frame(frame)
        return self.track(self.detect_regions(frame), frame.shape[:2])

    def track(self, regions: Sequence[Lumen], frame_size: tuple[int, int]) -> list[Lumen]:
        """Track one frame's untracked ``regions`` (from :meth:`detect_regions`, here or
        in another process) over the previous frames; ``frame_size`` is (H, W).
        Same contract as :meth:`detect`."""
        gate = self.gate_fraction * min(frame_size)
        track_of: list[_Track | None] = [None] * len(regions)
        if regions and self._tracks:
            pos = np.array([[r.x, r.y] for r in regions])
            prev = np.array([[t.x, t.y] for t in self._tracks])
            d = np.linalg.norm(pos[:, None, :] - prev[None, :, :], axis=2)
            cost = np.where(d <= gate, d, gate * 1e3 + d)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if d[r, c] <= gate:
                    track_of[r] = self._tracks[c]
        seen: set[int] = set()
        new_tracks: list[_Track] = []
        for i, r in enumerate(regions):
            t = track_of[i]
            if t is None:
                t = _Track(track_id=self._next_id, x=r.x, y=r.y)
                self._next_id += 1
                track_of[i] = t
            else:
                t.x, t.y, t.age, t.missed = r.x, r.y, t.age + 1, 0
            seen.add(t.track_id)
            new_tracks.append(t)
        for t in self._tracks:
            if t.track_id not in seen:
                t.missed += 1
                if t.missed <= self.max_missed:
                    new_tracks.append(t)
        self._tracks = new_tracks
        out = []
        for i, r in enumerate(regions):
            t = track_of[i]
            assert t is not None
            if r.parent_id is not None and not 0 <= r.parent_id < i:
                raise ValueError(f"lumen {i}'s parent {r.parent_id} must come before it")
            pt = track_of[r.parent_id] if r.parent_id is not None else None
            out.append(Lumen(track_id=t.track_id, x=r.x, y=r.y, area=r.area, level=r.level,
                             parent_id=pt.track_id if pt is not None else None,
                             darkness=r.darkness, age=t.age))
        return out


def _prune_openings(raws: list[_Raw], drop: set[int]) -> list[_Raw]:
    """``raws`` (parents before children) without the childless lumens in ``drop``: a
    lumen left with no child lumen goes too, one left with one is that child (its
    centre, the outer region's area and darkness, the parent's place in the tree)."""
    children: list[list[int]] = [[] for _ in raws]
    for i, r in enumerate(raws):
        if r.parent is not None:
            children[r.parent].append(i)
    alive = [False] * len(raws)
    for i in reversed(range(len(raws))):  # children after parents: decide them first
        alive[i] = any(alive[c] for c in children[i]) if children[i] else i not in drop
    out: list[_Raw] = []

    def emit(i: int, level: int, parent: int | None, outer: _Raw | None) -> None:
        live = [c for c in children[i] if alive[c]]
        top = outer or raws[i]
        if len(live) == 1:
            emit(live[0], level, parent, top)
            return
        out.append(_Raw(x=raws[i].x, y=raws[i].y, area=top.area, level=level, parent=parent,
                        darkness=top.darkness))
        idx = len(out) - 1
        for c in live:
            emit(c, level + 1, idx, None)

    for i, r in enumerate(raws):
        if r.parent is None and alive[i]:
            emit(i, 0, None, None)
    return out


def _solidity(contour: NDArray[np.int32], area: float) -> float:
    """Pixel area over convex-hull area of a component (1 = convex; an arc is low).

    The hull runs through boundary pixel centres, so half its perimeter (plus one
    pixel) is added back to compare it with a pixel count.
    """
    hull = cv2.convexHull(contour)
    hull_area = float(cv2.contourArea(hull)) + 0.5 * float(cv2.arcLength(hull, True)) + 1.0
    return min(1.0, float(area) / hull_area)
