"""The airway lumen of a chest CT without learned weights: an automatic trachea seed,
then region growing in wavefronts with explosion (leak) control per branch front and
a threshold raised step by step.

Method. The threshold search and the automatic seed follow K. Mori, J. Hasegawa,
J. Toriwaki, H. Anno, K. Katada, "Recognition of bronchus in three-dimensional X-ray
CT images with applications to virtualized bronchoscopy system", Proc. 13th ICPR,
1996 (a start point found in the trachea from its shape; region growing whose
threshold is raised while the extracted volume does not explode). The growth is the
wavefront region growing with explosion control of the Pulmonary Toolkit (T. Doel,
PTK, 2012, ``PTKAirwayRegionGrowingWithExplosionControl``: fronts one voxel step
thick, split into child fronts where the wavefront of the last few millimetres falls
into pieces, a front rejected when it grows past a multiple of its smallest size),
judged per front and per threshold, as the adaptive-threshold methods of the EXACT'09
comparison do (B. van Ginneken, W. Baggerman, E. M. van Rikxoort, "Robust
segmentation and anatomical labeling of the airway tree from thoracic CT scans",
MICCAI 2008, LNCS 5241:219-226; P. Lo et al., "Extraction of airways from CT
(EXACT'09)", IEEE TMI 31(11):2093-2107, 2012): a leak in one lobe stops that front,
not the whole tree. The lumen's edge is then put at half-way between the air and
what lies beyond it (the half-maximum rule of airway measurement).

1. Body and lungs (:func:`find_trachea_seed`): per axial slice (the voxel axis
   nearest the world's superior axis), air connected to the slice border is outside
   the body; inside it, voxels of -950..-500 HU are lung-like and must add up to
   ``min_lung_ml`` ("not a chest CT" otherwise).
2. Trachea seed: in each axial slice, 2-D components below -900 HU inside the body,
   of 100-600 mm2, roughly round (ellipse axis ratio and fill), within
   ``midline_mm`` of the body's left-right middle; components in consecutive slices
   whose centres lie within each other's radius form tracks. The longest track of at
   least ``min_track_mm`` that starts above the lungs' middle and ends among the
   lungs is the trachea; the seed is its cross-section ``seed_depth_mm`` below its
   top, and at most ``apex_margin_mm`` above the lungs' apex ("no trachea found"
   otherwise).
3. Thresholds (:func:`segment_airway`), on the CT smoothed by
   ``smoothing_sigma_mm``: from the trachea's air plus ``noise_margin`` times its
   noise (measured in the seed's cross-section; at least ``start_threshold_hu``) up
   in steps of ``threshold_step_hu``, never above ``max_threshold_hu`` nor above the
   HU that ``max_lung_fraction`` of the lung is darker than.
4. Growth, inside the body and below the seed's slice. Round 0 grows from the seed's
   cross-section at the first threshold; each later round first adds the one-voxel
   rim of the tree that its threshold admits, then grows new fronts from that rim
   (branch ends going on, side branches missed so far, leaks). A front grows one
   6-connected voxel layer per step; every step, the last ``wavefront_mm`` of it is
   split into 26-connected pieces, and two or more pieces still growing become child
   fronts (a bifurcation). A front explodes when a layer holds more than
   ``explosion_factor`` times the front's smallest layer (floored at
   ``min_front_mm3``), or more than ``cross_section_factor`` times the layer size of
   the branch it grew from (an airway gets narrower, not wider). An exploded front
   loses its layers back to the last one within 1.5 times its smallest, and those
   voxels are closed to every later front and round; the report lists each leak
   (round threshold, front, generation, where it started). A round that adds more
   than ``round_explosion_factor`` times the median of the rounds before (the
   parenchyma giving way in many places at once) is undone and ends the growth.
5. Edge and clean-up: a voxel next to the lumen joins when its HU is below half-way
   between the trachea's air and the brighter of the two voxels beyond it (the wall
   of a large airway; the parenchyma next to a small one, which then gains little);
   binary closing by ``closing_radius`` voxels, holes filled, the component holding
   the seed kept.

Limits: the growth needs the lumen darker than the lung around it; a bronchus whose
lumen never gets below the threshold cap (partial volume of small bronchi, thick
slices, mucus, a noisy low-dose scan) ends there, so the tree usually stops at the
segmental bronchi of a 1.5 mm CT and at the main bronchi of a 4 mm one. The trachea
above the seed (about a centimetre) and the larynx are left out. Fronts are counted
in voxels of the CT's grid, so very anisotropic voxels make the cross-section test
coarse. Emphysema next to a bronchus with a thin wall is the usual leak; the
explosion test removes it but may keep a voxel layer or two at the site. The trachea
must be roughly round and run ``min_track_mm`` inside the body.

Frames: voxel indices (i, j, k) are the CT's own; world points are in the CT's
``orientation`` (mm), as :meth:`CTVolume.to_world` gives them.

Modules: the seed search (steps 1-2) is :mod:`breathvl.ct.trachea_seed`, the
wavefront growth (step 4) :mod:`breathvl.ct.airway_growth`, the knobs
:mod:`breathvl.ct.segment_settings`; this module holds the thresholds, the rounds,
the edge and clean-up, and the report, and :func:`segment_airway` (every public
name of those modules is importable from here too).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from breathvl.ct.airway_growth import _Grower
from breathvl.ct.segment_settings import SegmentationSettings
from breathvl.ct.trachea_seed import (
    SeedSettings,
    _Chest,
    _seed_search,
    _survey,
    find_trachea_seed,
)
from breathvl.ct.volume import CTVolume, InvalidCT

__all__ = ["LEAK_LIST_MAX", "AirwaySegmentation", "SeedSettings", "SegmentationSettings",
           "find_trachea_seed", "segment_airway"]

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

OUTSIDE = np.float32(np.inf)  # the growth key of a voxel no front may enter
PAD = 2  # border of the growth grid, voxels (a rim voxel's outer neighbours stay inside)
LEAK_LIST_MAX = 50  # leaks listed in the report (all are counted)


@dataclass
class AirwaySegmentation:
    """The airway lumen of a CT and how it was found.

    Attributes:
        mask: (I, J, K) bool on the CT's grid, True in the airway lumen.
        report: JSON-ready: ``seed`` (voxel, world mm, the trachea track, the lung
            volume), ``thresholds_hu`` (the trachea's air and noise, the lung's cap,
            tried, used, one row per round), ``volume_ml``, ``half_maximum_rim_ml``,
            ``components`` (26-connected, before keeping the seed's), ``leaks``
            (count, rejected mL, the first ``LEAK_LIST_MAX`` with their threshold,
            front, generation, reason and start in world mm), ``wavefronts``
            (fronts, layers, splits), ``stopped`` (why the rounds ended early, or
            None), ``settings``, ``seconds``.
    """

    mask: BoolArray
    report: dict[str, Any]


def _pad_key(ct: CTVolume, chest: _Chest, seed: IntArray, cfg: SegmentationSettings
             ) -> tuple[NDArray[np.float32], IntArray, IntArray, float]:
    """The growth key (smoothed HU; +inf outside the body, above the seed's slice and
    in a border of PAD voxels), cropped to the body's bounding box and padded; with the
    crop's start, the padded shape, and the smoothed HU below which
    ``max_lung_fraction`` of the lung's voxels lie."""
    inside = chest.inside.copy()
    sup = chest.sup_axis
    above: list[Any] = [slice(None)] * 3
    above[sup] = slice(seed[sup] + 1, None) if chest.sup_sign > 0 else slice(0, seed[sup])
    inside[tuple(above)] = False
    hit = [np.flatnonzero(inside.any(axis=tuple(b for b in range(3) if b != a)))
           for a in range(3)]
    lo = np.array([h[0] for h in hit], dtype=np.int64)
    hi = np.array([h[-1] + 1 for h in hit], dtype=np.int64)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    raw = ct.hu[box]
    hu = raw
    sigma = cfg.smoothing_sigma_mm / ct.spacing
    if np.any(sigma >= 0.25):
        hu = ndimage.gaussian_filter(raw, np.where(sigma >= 0.25, sigma, 0.0), mode="nearest")
    inside = inside[box]
    lung = hu[inside & (raw < cfg.seed.body_hu)]
    lung_low = float(np.percentile(lung, 100.0 * cfg.max_lung_fraction)) if lung.size else 0.0
    key = np.where(inside, hu, OUTSIDE).astype(np.float32)
    key = np.pad(key, PAD, constant_values=OUTSIDE)
    return key, lo, np.array(key.shape, dtype=np.int64), lung_low


def _trachea_air(values: NDArray[np.float32]) -> tuple[float, float]:
    """The trachea's air: the median of the smoothed HU in the seed's cross-section,
    and the noise, 1.4826 times the median distance below it of the values below it
    (partial volume at the wall only ever brightens a voxel; the dark side is
    noise), HU."""
    med = float(np.median(values))
    below = med - values[values <= med]
    return med, float(1.4826 * np.median(below)) if below.size else 0.0


def _ball(radius: int) -> BoolArray:
    g = np.mgrid[-radius:radius + 1, -radius:radius + 1, -radius:radius + 1]
    return (g ** 2).sum(axis=0) <= radius * radius + (1 if radius == 1 else 0)


def segment_airway(ct: CTVolume, settings: SegmentationSettings | None = None
                   ) -> AirwaySegmentation:
    """The airway lumen of a chest CT (the method and its limits: the module
    docstring).

    Args:
        ct: the CT, in HU.
        settings: the method's knobs (default :class:`SegmentationSettings`).

    Returns:
        The lumen mask on the CT's grid (bool, True in the airway) and its report.

    Raises:
        InvalidCT: not a chest CT (too little lung), no trachea found, or a growth
            that keeps nothing beyond the seed.
    """
    cfg = settings or SegmentationSettings()
    t0 = time.perf_counter()
    secs: dict[str, float] = {}
    chest = _survey(ct, cfg.seed)
    seed, disk, seed_report = _seed_search(ct, chest, cfg.seed)
    secs["seed"] = time.perf_counter() - t0
    t = time.perf_counter()
    key, lo, pshape, lung_low = _pad_key(ct, chest, seed, cfg)
    secs["prepare"] = time.perf_counter() - t

    def flat(ijk: IntArray) -> IntArray:
        p = np.asarray(ijk, dtype=np.int64).reshape(-1, 3) - lo + PAD
        return np.ravel_multi_index(tuple(p.T), tuple(pshape))

    def world(idx: IntArray) -> NDArray[np.float64]:
        p = np.stack(np.unravel_index(idx, tuple(pshape)), axis=1) + lo - PAD
        return ct.to_world(p)

    grower = _Grower(key, ct.spacing, ct.voxel_volume, cfg, world)
    t = time.perf_counter()
    start = flat(disk)
    air_hu, noise_hu = _trachea_air(key.ravel()[start])
    # thresholds: from above the trachea's air and its noise (at least the start
    # threshold), never above the lung's darkest max_lung_fraction, nor the maximum
    top = min(cfg.max_threshold_hu, float(np.floor(lung_low)))
    first = min(max(cfg.start_threshold_hu, float(np.ceil(air_hu + cfg.noise_margin * noise_hu))),
                top)
    start = start[key.ravel()[start] < first]
    if start.size == 0:
        start = flat(seed)
    thresholds = np.arange(first, top + 1e-6, cfg.threshold_step_hu)
    if thresholds.size == 0:
        thresholds = np.array([first])
    rounds: list[dict[str, Any]] = []
    before = 0
    for r, thr in enumerate(thresholds):
        if time.perf_counter() - t0 > cfg.time_limit_s:
            grower.stopped = grower.stopped or f"time limit {cfg.time_limit_s:.0f} s"
            break
        tr = time.perf_counter()
        leaks0, fronts0 = len(grower.leaks), len(grower.fronts)
        if r == 0:
            root = grower.add_front(0, 0, float(start.size), [start], float(thr),
                               min_size=max(float(start.size), grower.floor), tested_from=1,
                               split_from=1 + grower.wave)
            grower.run_round([root])
            rim = 0
        else:
            saved = grower.owner.copy()
            rim, _ = grower.rim_round(float(thr))
        now = int((grower.owner > 0).sum())
        added = (now - before) * ct.voxel_volume / 1000.0
        row = {"threshold_hu": float(thr), "rim_voxels": rim,
               "fronts": len(grower.fronts) - fronts0, "leaks": len(grower.leaks) - leaks0,
               "added_ml": round(added, 3), "seconds": round(time.perf_counter() - tr, 3)}
        rounds.append(row)
        earlier = [x["added_ml"] for x in rounds[1:-1]]
        if r >= 2 and added > max(cfg.round_explosion_factor * float(np.median(earlier)),
                                  cfg.round_min_ml):
            # the whole tree took much more than the rounds before: the threshold
            # reaches the parenchyma in too many places (Mori 1996); undo the round
            grower.owner = saved
            row["undone"] = True
            for leak in grower.leaks[leaks0:]:
                leak["round_undone"] = True
            grower.stopped = (f"round at {thr:.0f} HU added {added:.2f} mL, more than "
                              f"{cfg.round_explosion_factor:g} x the median of the rounds "
                              "before")
            break
        before = now
        if grower.stopped:
            break
    secs["growth"] = time.perf_counter() - t

    t = time.perf_counter()
    half = grower.half_maximum_rim(air_hu) if cfg.half_maximum_rim else 0
    secs["rim"] = time.perf_counter() - t
    t = time.perf_counter()
    grown = (grower.owner > 0).reshape(tuple(pshape))[PAD:-PAD, PAD:-PAD, PAD:-PAD]
    mask = np.zeros(ct.shape, dtype=bool)
    mask[tuple(slice(int(a), int(a) + n) for a, n in zip(lo, grown.shape, strict=True))] = grown
    mask, components = _clean(mask, seed, cfg.closing_radius)
    secs["clean"] = time.perf_counter() - t
    voxels = int(mask.sum())
    if voxels <= len(disk):
        raise InvalidCT(f"{ct.source or 'CT'}: the airway growth from the trachea seed at "
                        f"{seed_report['world_mm']} mm kept nothing beyond the seed")
    secs["total"] = time.perf_counter() - t0
    used = [r["threshold_hu"] for r in rounds if r["added_ml"] > 0 and not r.get("undone")]
    leaks = grower.leaks
    report = {
        "method": "wavefront region growing with explosion control per front, threshold "
                  "raised per round (Mori 1996; PTK, Doel 2012; EXACT'09)",
        "seed": seed_report,
        "thresholds_hu": {"trachea_air_hu": round(air_hu, 1),
                          "trachea_noise_hu": round(noise_hu, 1),
                          "lung_limit_hu": round(lung_low, 1),
                          "tried": [float(x) for x in thresholds[:len(rounds)]],
                          "used": used, "highest_used": max(used) if used else None,
                          "rounds": rounds},
        "volume_ml": round(voxels * ct.voxel_volume / 1000.0, 3),
        "half_maximum_rim_ml": round(half * ct.voxel_volume / 1000.0, 3),
        "voxels": voxels,
        "components": components,
        "leaks": {"count": len(leaks),
                  "rejected_ml": round(sum(x["rejected_voxels"] for x in leaks)
                                       * ct.voxel_volume / 1000.0, 3),
                  "first": leaks[:LEAK_LIST_MAX]},
        "wavefronts": {"fronts": len(grower.fronts) - 1, "layers": grower.layers_grown,
                       "splits": grower.splits, "wavefront_layers": grower.wave,
                       "floor_voxels": grower.floor,
                       "generation_stops": grower.generation_stops,
                       "deepest_generation": max(f.generation for f in grower.fronts)},
        "stopped": grower.stopped,
        "settings": _settings_dict(cfg),
        "seconds": {k: round(v, 3) for k, v in secs.items()},
    }
    return AirwaySegmentation(mask, report)


def _settings_dict(cfg: SegmentationSettings) -> dict[str, Any]:
    d = asdict(cfg)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _clean(mask: BoolArray, seed: IntArray, radius: int) -> tuple[BoolArray, int]:
    """Closing, holes filled, the seed's 26-connected component; with the number of
    components before that."""
    if not mask.any():
        return mask, 0
    hit = [np.flatnonzero(mask.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    pad = radius + 1
    lo = np.array([max(h[0] - pad, 0) for h in hit])
    hi = np.array([min(h[-1] + 1 + pad, n) for h, n in zip(hit, mask.shape, strict=True)])
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    sub = np.pad(mask[box], pad)
    if radius > 0:
        sub = ndimage.binary_closing(sub, structure=_ball(radius))
    sub = ndimage.binary_fill_holes(sub)
    lab, n = ndimage.label(sub, structure=np.ones((3, 3, 3), dtype=bool))
    s = tuple(int(v) for v in np.asarray(seed) - lo + pad)
    keep = lab[s] if lab[s] else int(np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    sub = (lab == keep)[pad:-pad, pad:-pad, pad:-pad]
    out = np.zeros_like(mask)
    out[box] = sub
    return out, int(n)
