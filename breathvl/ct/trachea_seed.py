"""The automatic trachea seed of a chest CT (steps 1-2 of
:mod:`breathvl.ct.segment`'s method), after K. Mori, J. Hasegawa, J. Toriwaki,
H. Anno, K. Katada, "Recognition of bronchus in three-dimensional X-ray CT images
with applications to virtualized bronchoscopy system", Proc. 13th ICPR, 1996 (a
start point found in the trachea from its shape).

What it does is steps 1 (body and lungs) and 2 (the trachea seed) of the method
in :mod:`breathvl.ct.segment`'s docstring.

The segmentation (:func:`breathvl.ct.segment.segment_airway`) takes the body
outline, the superior axis and the seed's cross-section from here (``_survey``,
``_seed_search``). The CT is in HU; areas are in mm2, volumes in mL.

Frames: voxel indices (i, j, k) are the CT's own; world points are in the CT's
``orientation`` (mm), as :meth:`CTVolume.to_world` gives them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from breathvl.ct.volume import CTVolume, InvalidCT

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


# ---------------------------------------------------------------------- settings

@dataclass(frozen=True)
class SeedSettings:
    """How the trachea is found (:func:`find_trachea_seed`).

    Attributes:
        body_hu: tissue threshold of the body outline, HU (air below it).
        lung_range_hu: (low, high) HU range of lung-like voxels inside the body.
        min_lung_ml: lung-like volume a chest CT has at least, mL.
        air_hu: the trachea's lumen is below this, HU.
        area_mm2: (min, max) cross-section of the trachea in an axial slice, mm2 (the
            least as far as its air shows: a disc one pixel narrower).
        min_axis_ratio: minor / major axis of the cross-section's ellipse, at least.
        min_fill: area over the area of that ellipse, at least (1 for an ellipse).
        midline_mm: the centre's greatest left-right distance from the middle of the
            body in that slice, mm.
        min_track_mm: the trachea's least length along the slices, mm.
        seed_depth_mm: the seed's distance below the top of the track, mm (at most a
            quarter of the track) ...
        apex_margin_mm: ... and its greatest height above the lungs' apex (the
            highest slice with a quarter of the largest lung area), mm, so that a CT
            reaching up into the neck does not seed in the larynx; the seed stays in
            the track's upper half.
    """

    body_hu: float = -500.0
    lung_range_hu: tuple[float, float] = (-950.0, -500.0)
    min_lung_ml: float = 250.0
    air_hu: float = -900.0
    area_mm2: tuple[float, float] = (100.0, 600.0)
    min_axis_ratio: float = 0.4
    min_fill: float = 0.6
    midline_mm: float = 40.0
    min_track_mm: float = 30.0
    seed_depth_mm: float = 10.0
    apex_margin_mm: float = 30.0


# ------------------------------------------------------------------ body and seed

@dataclass
class _Chest:
    """What the seed search learns about the CT.

    Attributes:
        inside: (I, J, K) bool, inside the body (not air connected to a slice's border).
        sup_axis: the voxel axis nearest the world's superior axis.
        sup_sign: +1 when the index along ``sup_axis`` grows superiorly, else -1.
        lung_ml: lung-like volume inside the body, mL.
        lung_hu: median HU of the lung-like voxels.
        lung_area_mm2: (slices,) lung-like area of each axial slice, mm2.
    """

    inside: BoolArray
    sup_axis: int
    sup_sign: int
    lung_ml: float
    lung_hu: float
    lung_area_mm2: NDArray[np.float64]


def _superior_axis(ct: CTVolume) -> tuple[int, int]:
    cols = ct.affine[:3, :3] / np.linalg.norm(ct.affine[:3, :3], axis=0)
    axis = int(np.argmax(np.abs(cols[2])))
    if abs(cols[2, axis]) < np.cos(np.deg2rad(45.0)):
        raise InvalidCT(f"{ct.source or 'CT'}: no voxel axis within 45 degrees of the "
                        "patient's superior axis; axial slices are needed")
    return axis, int(np.sign(cols[2, axis]))


def _in_plane(axis: int, full: bool) -> NDArray[np.bool_]:
    """3x3x3 structure connecting voxels of one slice across ``axis`` only (4- or
    8-connected in the slice)."""
    s = np.zeros((3, 3, 3), dtype=bool)
    plane = np.ones((3, 3), dtype=bool) if full else ndimage.generate_binary_structure(2, 1)
    idx: list[Any] = [slice(None)] * 3
    idx[axis] = 1
    s[tuple(idx)] = plane
    return s


def _survey(ct: CTVolume, cfg: SeedSettings) -> _Chest:
    hu = ct.hu
    name = ct.source or "CT"
    if float(hu.min()) > cfg.body_hu:
        raise InvalidCT(f"not a chest CT: {name} has no voxel below {cfg.body_hu:.0f} HU (no "
                        "air at all); is it in Hounsfield units?")
    sup, sign = _superior_axis(ct)
    inside = ndimage.binary_fill_holes(hu > cfg.body_hu, structure=_in_plane(sup, False))
    lo, hi = cfg.lung_range_hu
    lung = inside & (hu > lo) & (hu < hi)
    lung_ml = float(lung.sum()) * ct.voxel_volume / 1000.0
    if lung_ml < cfg.min_lung_ml:
        raise InvalidCT(f"not a chest CT: {name} holds {lung_ml:.0f} mL of lung-like voxels "
                        f"({lo:.0f}..{hi:.0f} HU inside the body), a chest CT has at least "
                        f"{cfg.min_lung_ml:.0f} mL (a head, neck or abdomen CT, or no lungs "
                        "in the field of view?)")
    others = tuple(a for a in range(3) if a != sup)
    pixel = ct.voxel_volume / float(ct.spacing[sup])
    area = lung.sum(axis=others).astype(np.float64) * pixel
    lung_hu = float(np.median(hu[lung]))
    return _Chest(inside, sup, sign, lung_ml, lung_hu, area)


@dataclass(eq=False)
class _Candidate:
    """A trachea candidate: one air component of one axial slice."""

    slice: int
    label: int
    area_mm2: float
    centre: NDArray[np.float64]  # (3,) world mm
    radius_mm: float


def _candidates(ct: CTVolume, chest: _Chest, cfg: SeedSettings
                ) -> tuple[dict[int, list[_Candidate]], NDArray[np.int32], dict[str, int]]:
    """Round, midline air components of every axial slice, by slice index."""
    sup = chest.sup_axis
    air = chest.inside & (ct.hu < cfg.air_hu)
    labels, n = ndimage.label(air, structure=_in_plane(sup, True))
    labels = labels.astype(np.int32, copy=False)
    counts = {"air_components": int(n)}
    if n == 0:
        return {}, labels, counts
    pixel = ct.voxel_volume / float(ct.spacing[sup])
    sizes = np.bincount(labels.ravel(), minlength=n + 1).astype(np.float64)
    area = sizes * pixel
    # partial volume: of a trachea of the least area only the pixels wholly inside
    # it are air, a disc one pixel narrower
    d_min = 2.0 * np.sqrt(cfg.area_mm2[0] / np.pi) - np.sqrt(pixel)
    least = 0.25 * np.pi * max(d_min, np.sqrt(pixel)) ** 2
    keep = (area >= least) & (area <= cfg.area_mm2[1])
    keep[0] = False
    counts["area_in_range"] = int(keep.sum())
    if not keep.any():
        return {}, labels, counts
    lab_of = np.flatnonzero(keep)
    remap = np.zeros(n + 1, dtype=np.int64)
    remap[lab_of] = np.arange(1, len(lab_of) + 1)
    flat = labels.ravel()
    vox = np.flatnonzero(keep[flat])
    ids = remap[flat[vox]]
    ijk = np.stack(np.unravel_index(vox, labels.shape), axis=1).astype(np.float64)
    m = len(lab_of) + 1
    cnt = np.bincount(ids, minlength=m)[1:].astype(np.float64)
    mean = np.stack([np.bincount(ids, ijk[:, a], m)[1:] for a in range(3)], 1) / cnt[:, None]
    second = np.empty((m - 1, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s = np.bincount(ids, ijk[:, a] * ijk[:, b], m)[1:] / cnt
            second[:, a, b] = second[:, b, a] = s - mean[:, a] * mean[:, b]
    rot = ct.affine[:3, :3]
    cov = np.einsum("ij,njk,lk->nil", rot, second, rot)
    ev = np.linalg.eigvalsh(cov)[:, ::-1]  # descending; the third is ~0 (one slice)
    # a filled ellipse of semi-axes a, b has variances a^2/4 and b^2/4 (plus the
    # pixel's own 1/12 per axis, negligible here)
    a_mm = 2.0 * np.sqrt(np.maximum(ev[:, 0], 1e-9))
    b_mm = 2.0 * np.sqrt(np.maximum(ev[:, 1], 1e-9))
    areas = area[lab_of]
    fill = areas / (np.pi * a_mm * b_mm)
    round_ = (b_mm / a_mm >= cfg.min_axis_ratio) & (fill >= cfg.min_fill)
    counts["round"] = int(round_.sum())
    centres = ct.to_world(mean)
    # the body's left-right middle per slice: the mean world x of the inside voxels
    a0, a1 = (a for a in range(3) if a != sup)
    ins = np.moveaxis(chest.inside, sup, -1)  # (len a0, len a1, slices)
    n_in = np.maximum(ins.sum(axis=(0, 1)).astype(np.float64), 1.0)
    u = (np.arange(ins.shape[0])[:, None] * ins.sum(axis=1)).sum(axis=0) / n_in
    v = (np.arange(ins.shape[1])[:, None] * ins.sum(axis=0)).sum(axis=0) / n_in
    x_mid = (ct.affine[0, a0] * u + ct.affine[0, a1] * v
             + ct.affine[0, sup] * np.arange(ins.shape[2]) + ct.affine[0, 3])
    out: dict[int, list[_Candidate]] = {}
    midline = 0
    for c in np.flatnonzero(round_):
        sl = int(round(mean[c, sup]))
        if abs(centres[c, 0] - x_mid[sl]) > cfg.midline_mm:
            continue
        midline += 1
        out.setdefault(sl, []).append(_Candidate(sl, int(lab_of[c]), float(areas[c]),
                                                 centres[c], float(np.sqrt(areas[c] / np.pi))))
    counts["midline"] = midline
    return out, labels, counts


def _tracks(cands: dict[int, list[_Candidate]], sup_sign: int, gap: int = 1
            ) -> list[list[_Candidate]]:
    """Chains of candidates in consecutive slices (``gap`` missing slices allowed),
    from the superior end down; a candidate joins the chain whose last centre is
    nearest, within the larger radius of the two."""
    order = sorted(cands, reverse=sup_sign > 0)  # superior first
    step = -sup_sign
    done: list[list[_Candidate]] = []
    active: list[list[_Candidate]] = []
    for sl in order:
        here = cands[sl]
        alive: list[list[_Candidate]] = []
        for t in active:
            (alive if (sl - t[-1].slice) * step <= gap + 1 else done).append(t)
        pairs = sorted((float(np.linalg.norm(t[-1].centre[:2] - c.centre[:2])), ti, ci)
                       for ti, t in enumerate(alive) for ci, c in enumerate(here))
        used_t: set[int] = set()
        used_c: set[int] = set()
        for d, ti, ci in pairs:
            if ti in used_t or ci in used_c:
                continue
            if d <= max(alive[ti][-1].radius_mm, here[ci].radius_mm):
                alive[ti].append(here[ci])
                used_t.add(ti)
                used_c.add(ci)
        active = alive + [[c] for ci, c in enumerate(here) if ci not in used_c]
    return done + active


def _seed_search(ct: CTVolume, chest: _Chest, cfg: SeedSettings
                 ) -> tuple[IntArray, IntArray, dict[str, Any]]:
    """(seed voxel (3,), seed cross-section voxels (N, 3), report)."""
    sup = chest.sup_axis
    cands, labels, counts = _candidates(ct, chest, cfg)
    step_mm = float(ct.spacing[sup])
    tracks = _tracks(cands, chest.sup_sign)
    lung_slices = np.flatnonzero(chest.lung_area_mm2 > 0.25 * chest.lung_area_mm2.max())
    if len(lung_slices) == 0:  # pragma: no cover - _survey found lungs
        raise InvalidCT("not a chest CT: no slice holds lung")
    z_of = ct.affine[2, sup] * np.arange(labels.shape[sup])
    lung_z = (z_of[lung_slices].min(), z_of[lung_slices].max())
    lung_mid = 0.5 * (lung_z[0] + lung_z[1])

    def length(t: list[_Candidate]) -> float:
        return (abs(t[-1].slice - t[0].slice) + 1) * step_mm

    def fits(t: list[_Candidate]) -> bool:
        top, bottom = z_of[t[0].slice], z_of[t[-1].slice]
        return (length(t) >= cfg.min_track_mm and top >= lung_mid - 1e-6
                and lung_z[0] <= bottom <= lung_z[1])

    good = [t for t in tracks if fits(t)]
    if not good:
        longest = max(tracks, key=length) if tracks else None
        what = (f"the longest ran {length(longest):.0f} mm from z = "
                f"{longest[0].centre[2]:.0f} mm" if longest else "none was found")
        raise InvalidCT(
            f"no trachea found: no round air column (below {cfg.air_hu:.0f} HU, "
            f"{cfg.area_mm2[0]:.0f}-{cfg.area_mm2[1]:.0f} mm2, within {cfg.midline_mm:.0f} mm "
            f"of the body's left-right middle) runs {cfg.min_track_mm:.0f} mm or more down "
            f"from above the lungs' middle into them; {what} "
            f"({counts.get('midline', 0)} candidate cross-sections in "
            f"{len(cands)} slices)")
    best = max(good, key=lambda t: (length(t), z_of[t[0].slice]))
    # seed_depth_mm below the top, and no higher than apex_margin_mm above the lungs'
    # apex (a CT of the neck too: the larynx and pharynx stay out), in the upper
    # half of the track
    z_top = z_of[best[0].slice]
    z_seed = min(z_top - min(cfg.seed_depth_mm, 0.25 * length(best)),
                 lung_z[1] + cfg.apex_margin_mm)
    zs = np.array([z_of[c.slice] for c in best])
    k = min(int(np.argmin(np.abs(zs - z_seed))), len(best) // 2)
    c = best[k]
    disk_flat = np.flatnonzero(labels.ravel() == c.label)
    disk = np.stack(np.unravel_index(disk_flat, labels.shape), axis=1).astype(np.int64)
    ijk_c = ct.to_index(c.centre)[0]
    seed = disk[int(np.argmin(np.linalg.norm(disk - ijk_c, axis=1)))]
    report = {
        "voxel": [int(v) for v in seed],
        "world_mm": [round(float(v), 2) for v in ct.to_world(seed)[0]],
        "frame": ct.orientation,
        "cross_section_mm2": round(c.area_mm2, 1),
        "track": {"length_mm": round(length(best), 1),
                  "top_mm": [round(float(v), 1) for v in best[0].centre],
                  "bottom_mm": [round(float(v), 1) for v in best[-1].centre],
                  "slices": len(best)},
        "tracks_considered": len(good),
        "candidates": counts,
        "lung_ml": round(chest.lung_ml, 1),
        "lung_median_hu": round(chest.lung_hu, 1),
    }
    return seed, disk, report


def find_trachea_seed(ct: CTVolume, settings: SeedSettings | None = None
                      ) -> tuple[IntArray, dict[str, Any]]:
    """A voxel inside the trachea, found automatically (steps 1-2 of the module
    docstring).

    Returns:
        (3,) int64 voxel index (i, j, k) on the CT's grid, and a JSON-ready report
        (``world_mm`` in the CT's frame, the trachea track, the lung volume).

    Raises:
        InvalidCT: ``"not a chest CT: ..."`` when the body holds too little lung,
            ``"no trachea found: ..."`` when no air column qualifies.
    """
    cfg = settings or SeedSettings()
    chest = _survey(ct, cfg)
    seed, _, report = _seed_search(ct, chest, cfg)
    return seed, report
