"""Phantom patients: a human-like, named airway tree and its watertight surface.

For a seed, :func:`generate_phantom_tree` perturbs the nominal anatomy of
:mod:`breathvl.airway.anatomy` (lengths and radii by up to +-15 %, directions by up to
``direction_jitter_deg``), bends each branch gently, and adds one to two further
generations below every segmental bronchus, named by hierarchy (``RB1.a``,
``RB1.a.1``). Branches that would run into an unrelated branch are re-drawn.
:func:`generate_phantom` turns the tree into a surface (SDF of tapered capsules,
marching cubes, smoothing, decimation) and computes the landmark points, so the
map's centerline tree is exactly the one that generated the surface.

Frame: RAS (+x right, +y anterior, +z superior), mm; the trachea starts at the
origin and runs down (-z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from breathvl.airway.anatomy import NOMINAL_TREE, SEGMENTAL
from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import Branch, CenterlineTree

FloatArray = NDArray[np.float64]
GENERATOR_VERSION = "phantom-1"


@dataclass(frozen=True)
class PhantomSettings:
    """Knobs of the phantom generator.

    Attributes:
        variation: relative variation of lengths and radii (0.15 = +-15 %).
        direction_jitter_deg: maximum random tilt of a branch direction, degrees.
        point_spacing: centerline point spacing, mm.
        extra_generations: (min, max) generations added below each segmental bronchus.
        voxel_size: SDF grid spacing for the surface, mm.
        target_faces: triangle budget after decimation.
    """

    variation: float = 0.15
    direction_jitter_deg: float = 8.0
    point_spacing: float = 2.0
    extra_generations: tuple[int, int] = (1, 2)
    voxel_size: float = 0.45
    target_faces: int = 120_000


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v)


def _perpendicular(d: FloatArray, rng: np.random.Generator) -> FloatArray:
    a = rng.normal(size=3)
    a -= np.dot(a, d) * d
    return _unit(a)


def _tilt(d: FloatArray, max_deg: float, rng: np.random.Generator) -> FloatArray:
    axis = _perpendicular(d, rng)
    angle = np.deg2rad(rng.uniform(0.0, max_deg))
    return _unit(Rotation.from_rotvec(axis * angle).apply(d))


def _polyline(start: FloatArray, direction: FloatArray, length: float, spacing: float,
              rng: np.random.Generator) -> FloatArray:
    """A gently bent polyline from ``start`` along ``direction`` (bend <= 4 % of length)."""
    n = max(2, int(np.ceil(length / spacing)) + 1)
    s = np.linspace(0.0, 1.0, n)
    bend = _perpendicular(direction, rng) * rng.uniform(0.0, 0.04) * length
    pts = start + np.outer(s * length, direction) + np.outer(4 * s * (1 - s), bend)
    pts[0] = start
    return pts


@dataclass
class _Draft:
    name: str
    parent: str | None
    generation: int
    points: FloatArray
    radii: FloatArray


def _collides(draft: _Draft, placed: dict[str, _Draft], related: set[str],
              clearance: float) -> bool:
    """True when the branch's distal part comes closer than ``clearance`` mm to the
    wall of a placed branch it is not related to (parent, siblings, ancestors)."""
    others = [d for n, d in placed.items() if n not in related]
    if not others:
        return False
    pts = np.concatenate([d.points for d in others])
    rad = np.concatenate([d.radii for d in others])
    # skip the junction at the branch start: it touches its parent by construction
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(draft.points, axis=0), axis=1))])
    keep = s > 1.5 * draft.radii[0] + 2.0
    if not keep.any():
        return False
    tree = cKDTree(pts)
    dist, idx = tree.query(draft.points[keep], k=1)
    return bool(np.any(dist - rad[idx] - draft.radii[keep] < clearance))


def generate_phantom_tree(seed: int, settings: PhantomSettings | None = None) -> CenterlineTree:
    """The named centerline tree of phantom ``seed`` (no landmarks yet)."""
    cfg = settings or PhantomSettings()
    rng = np.random.default_rng(seed)
    var = cfg.variation
    placed: dict[str, _Draft] = {}
    children: dict[str, list[str]] = {}

    def place(name: str, parent: str | None, generation: int, start: FloatArray,
              direction: FloatArray, length: float, radius: float, jitter_deg: float) -> None:
        related = {name}
        if parent is not None:
            related |= {parent, *children.get(parent, [])}
            node = placed[parent].parent
            while node is not None:
                related.add(node)
                node = placed[node].parent
        # siblings-to-be share the start: relate everything that starts at the same point
        related |= {n for n, d in placed.items() if np.allclose(d.points[0], start)}
        draft = None
        for attempt in range(25):
            length_i = length * rng.uniform(1 - var, 1 + var)
            radius_i = radius * rng.uniform(1 - var, 1 + var)
            if parent is not None:
                radius_i = min(radius_i, 0.95 * placed[parent].radii[-1])
            d = _tilt(direction, jitter_deg * (1 + attempt / 5), rng)
            pts = _polyline(start, d, length_i, cfg.point_spacing, rng)
            taper = np.linspace(1.0, rng.uniform(0.86, 0.95), len(pts))
            draft = _Draft(name, parent, generation, pts, radius_i * taper)
            if not _collides(draft, placed, related, clearance=0.6):
                break
        assert draft is not None
        placed[name] = draft
        children.setdefault(name, [])
        if parent is not None:
            children[parent].append(name)

    for nb in NOMINAL_TREE:
        if nb.parent is None:
            start = np.zeros(3)
            generation = 0
        else:
            start = placed[nb.parent].points[-1]
            generation = placed[nb.parent].generation + 1
        place(nb.name, nb.parent, generation, start, _unit(np.asarray(nb.direction, float)),
              nb.length, nb.radius, cfg.direction_jitter_deg)

    lo, hi = cfg.extra_generations
    for seg in SEGMENTAL:
        extra = int(rng.integers(lo, hi + 1))
        frontier = [seg]
        for level in range(extra):
            nxt = []
            for parent in frontier:
                pd = placed[parent]
                axis_dir = _unit(pd.points[-1] - pd.points[-2])
                normal = _perpendicular(axis_dir, rng)
                for k, sign in enumerate((1.0, -1.0)):
                    angle = np.deg2rad(rng.uniform(25.0, 40.0)) * sign
                    d = _unit(Rotation.from_rotvec(normal * angle).apply(axis_dir))
                    name = f"{parent}.{'ab'[k]}" if level == 0 else f"{parent}.{k + 1}"
                    base_len = 10.0 if level == 0 else 8.0
                    place(name, parent, pd.generation + 1, pd.points[-1], d, base_len,
                          pd.radii[-1] * rng.uniform(0.74, 0.84), 4.0)
                    nxt.append(name)
            frontier = nxt

    branches = [Branch(name=d.name, parent=d.parent, children=tuple(children[d.name]),
                       generation=d.generation, points=d.points, radii=d.radii)
                for d in placed.values()]
    return CenterlineTree(branches, orientation="RAS")


def generate_phantom(seed: int, settings: PhantomSettings | None = None,
                     progress: bool = False) -> AirwayMap:
    """A phantom patient: named tree, watertight smooth surface, landmark points."""
    from breathvl.airway.landmarks import compute_landmarks
    from breathvl.sim.surface import surface_from_tree

    cfg = settings or PhantomSettings()
    tree = generate_phantom_tree(seed, cfg)
    mesh = surface_from_tree(tree, voxel_size=cfg.voxel_size, target_faces=cfg.target_faces,
                             progress=progress)
    amap = AirwayMap(mesh, tree, {"generator": GENERATOR_VERSION, "seed": int(seed)})
    tree = compute_landmarks(amap)
    return AirwayMap(mesh, tree, amap.meta)
