"""The wavefront region growing with explosion control behind
:func:`breathvl.ct.segment.segment_airway` (step 4 of :mod:`breathvl.ct.segment`'s
method), after the Pulmonary Toolkit (T. Doel, PTK, 2012,
``PTKAirwayRegionGrowingWithExplosionControl``): fronts one voxel step thick, split
into child fronts where the wavefront of the last few millimetres falls into
pieces, a front rejected when it grows past a multiple of its smallest size.

A front grows one 6-connected voxel layer per step; every step, the last
``wavefront_mm`` of it is split into 26-connected pieces, and two or more pieces
still growing become child fronts (a bifurcation). A front explodes when a layer
holds more than ``explosion_factor`` times the front's smallest layer (floored at
``min_front_mm3``), or more than ``cross_section_factor`` times the layer size of
the branch it grew from. An exploded front loses its layers back to the last one
within 1.5 times its smallest, and those voxels are closed to every later front and
round; each leak is recorded (threshold, front, generation, where it started).

Frames and units: the grower works on a flat copy of a padded crop of the CT (the
growth key: smoothed HU, +inf where no front may enter); voxel indices are flat
indices into that padded grid, layer sizes are voxel counts; the caller's
``to_world`` maps them to world mm in the CT's ``orientation`` (for the leaks'
``start_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from breathvl.ct.segment_settings import SegmentationSettings

IntArray = NDArray[np.int64]


# ------------------------------------------------------------------------ growth

@dataclass(eq=False)
class _Front:
    """One growing front: the layers of one branch piece.

    Attributes:
        layers: flat voxel indices (padded grid) of each layer, oldest first.
        ref: layer size, voxels, of the branch this front grew from (the cap).
        min_size: smallest layer so far, voxels (floored), from ``tested_from`` on.
        tested_from: the first layer the explosion tests apply to.
        split_from: no split before this many layers.
        branch_size: once done, the layer size fronts growing out of this one take
            as their ``ref``: the median of its layers when it has at least two
            wavefronts of them, else its own ``ref``.
    """

    id: int
    parent: int
    generation: int
    ref: float
    layers: list[IntArray]
    threshold: float
    min_size: float = np.inf
    tested_from: int = 1
    split_from: int = 1
    branch_size: float = 0.0
    exploded: bool = False


class _Grower:
    """The wavefront growth on a padded copy of the CT (see the module docstring)."""

    def __init__(self, key: NDArray[np.float32], spacing: NDArray[np.float64],
                 voxel_volume: float, cfg: SegmentationSettings, to_world: Any) -> None:
        self.key = key.ravel()
        self.shape = key.shape
        self.cfg = cfg
        self.to_world = to_world  # padded flat index array -> (N, 3) world mm
        st = np.array([key.shape[1] * key.shape[2], key.shape[2], 1], dtype=np.int64)
        self.off6 = np.concatenate([st, -st])
        self.owner = np.zeros(key.size, dtype=np.int32)  # 0 free, >0 front id, -1 closed
        self.fronts: list[_Front] = [_Front(0, 0, 0, 0.0, [], 0.0)]  # id 0: nobody
        self.floor = max(3.0, round(cfg.min_front_mm3 / voxel_volume))
        self.wave = max(2, int(np.ceil(cfg.wavefront_mm / float(spacing.max()))))
        self.struct26 = np.ones((3, 3, 3), dtype=bool)
        self.leaks: list[dict[str, Any]] = []
        self.layers_grown = 0
        self.splits = 0
        self.generation_stops = 0
        self.stopped: str | None = None

    # -- helpers
    def _branch_size(self, f: _Front, layers: list[IntArray] | None = None) -> float:
        sizes = [len(x) for x in (f.layers if layers is None else layers)]
        if len(sizes) >= 2 * self.wave or f.ref <= 0:
            return float(np.median(sizes)) if sizes else f.ref
        return f.ref

    def add_front(self, parent: int, generation: int, ref: float, layers: list[IntArray],
             threshold: float, **kw: Any) -> _Front:
        f = _Front(len(self.fronts), parent, generation, ref, layers, threshold, **kw)
        self.fronts.append(f)
        for layer in layers:
            self.owner[layer] = f.id
        return f

    def _components(self, idx: IntArray) -> tuple[NDArray[np.int32], int]:
        ijk = np.stack(np.unravel_index(idx, self.shape), axis=1)
        lo = ijk.min(axis=0)
        ijk -= lo
        box = np.zeros(tuple(ijk.max(axis=0) + 1), dtype=bool)
        box[tuple(ijk.T)] = True
        lab, n = ndimage.label(box, structure=self.struct26)
        return lab[tuple(ijk.T)], int(n)

    def _grow_layer(self, front: IntArray, threshold: float) -> IntArray:
        nb = (front[:, None] + self.off6[None, :]).ravel()
        nb = nb[self.key[nb] < threshold]
        nb = nb[self.owner[nb] == 0]
        return np.unique(nb) if nb.size else nb

    # -- one front
    def _explode(self, f: _Front, reason: str, size: int, cap: float) -> None:
        sizes = [len(x) for x in f.layers]
        # back to the last layer still within 1.5 x the smallest: the leak's flare goes
        keep = len(sizes) - 1
        while keep > 0 and sizes[keep - 1] > 1.5 * f.min_size:
            keep -= 1
        rejected = np.concatenate(f.layers[keep:])
        self.owner[rejected] = -1
        start = f.layers[keep]
        f.layers = f.layers[:keep]
        f.exploded = True
        f.branch_size = self._branch_size(f)
        where = self.to_world(start).mean(axis=0)
        self.leaks.append({
            "threshold_hu": float(f.threshold), "front": f.id, "generation": f.generation,
            "reason": reason, "layer": len(sizes) - 1, "layer_voxels": int(size),
            "smallest_layer_voxels": float(f.min_size), "cap_voxels": round(float(cap), 1),
            "rejected_voxels": int(rejected.size),
            "start_mm": [round(float(v), 1) for v in where],
        })

    def _split(self, f: _Front) -> list[_Front] | None:
        w = self.wave
        wave = f.layers[-w:]
        sizes = [len(x) for x in wave]
        lab, n = self._components(np.concatenate(wave))
        if n < 2:
            return None
        newest = lab[-sizes[-1]:]
        pieces = np.bincount(lab, minlength=n + 1)
        # a piece of a few voxels is noise on the wall, not a branch: it stays
        growing = np.array([g for g in np.unique(newest) if pieces[g] >= 2 * self.floor])
        if len(growing) < 2:
            return None
        bounds = np.cumsum([0, *sizes])
        ref = self._branch_size(f, f.layers[:-w])
        children: list[_Front] = []
        parent_rest: list[IntArray] = []
        per_child: dict[int, list[IntArray]] = {int(g): [] for g in growing}
        for li, layer in enumerate(wave):
            ll = lab[bounds[li]:bounds[li + 1]]
            moving = np.isin(ll, growing)
            parent_rest.append(layer[~moving])
            for g in growing:
                part = layer[ll == g]
                if part.size:
                    per_child[int(g)].append(part)
        f.layers = f.layers[:-w] + [x for x in parent_rest if x.size]
        f.branch_size = ref
        self.splits += 1
        for g in growing:
            layers = per_child[int(g)]
            smallest = max(self.floor, float(min(len(x) for x in layers)))
            children.append(self.add_front(f.id, f.generation + 1, ref, layers, f.threshold,
                                      min_size=smallest, tested_from=len(layers),
                                      split_from=len(layers) + w))
        return children

    def _run(self, f: _Front) -> list[_Front]:
        """Grow ``f`` until it ends, explodes or splits; the children to grow next."""
        cfg = self.cfg
        if f.generation > cfg.max_generations:
            self.generation_stops += 1
            f.branch_size = self._branch_size(f)
            return []
        cap = max(cfg.cross_section_factor * f.ref, cfg.explosion_factor * self.floor)
        while True:
            new = self._grow_layer(f.layers[-1], f.threshold)
            if new.size == 0:
                f.branch_size = self._branch_size(f)
                return []
            self.owner[new] = f.id
            f.layers.append(new)
            self.layers_grown += 1
            k, n = len(f.layers) - 1, int(new.size)
            if k >= f.tested_from:
                if n > cap:
                    self._explode(f, "cross-section", n, cap)
                    return []
                if n > cfg.explosion_factor * f.min_size:
                    self._explode(f, "growth", n, cap)
                    return []
                f.min_size = min(f.min_size, max(float(n), self.floor))
            if len(f.layers) >= max(f.split_from, self.wave):
                children = self._split(f)
                if children is not None:
                    return children

    def run_round(self, starts: list[_Front]) -> None:
        stack = list(starts)
        while stack:
            f = stack.pop()
            if len(self.fronts) > self.cfg.max_fronts:
                self.stopped = f"more than {self.cfg.max_fronts} fronts"
                f.branch_size = self._branch_size(f)
                continue
            stack.extend(self._run(f))

    def half_maximum_rim(self, air_hu: float) -> int:
        """Add the outer neighbours of the grown lumen that are more air than what
        lies beyond them: a voxel next to the lumen (6-connected) joins when its HU
        is below the half-way point between the trachea's air and the brighter of
        the two voxels beyond it, away from the lumen (the wall, tissue, or the
        parenchyma where no wall shows). Returns the voxels added."""
        acc = self.accepted()
        add: list[IntArray] = []
        for d in self.off6:
            v = acc + d
            v = v[(self.owner[v] == 0) & np.isfinite(self.key[v])]
            if v.size == 0:
                continue
            beyond = np.maximum(self.key[v + d], self.key[v + 2 * d])
            beyond = np.where(np.isfinite(beyond), beyond, -np.inf)
            add.append(v[self.key[v] < 0.5 * (air_hu + beyond)])
        if not add:
            return 0
        new = np.unique(np.concatenate(add))
        self.owner[new] = self.owner[acc[0]]
        return int(new.size)

    # -- rounds
    def accepted(self) -> IntArray:
        return np.flatnonzero(self.owner > 0)

    def rim_round(self, threshold: float) -> tuple[int, int]:
        """The one-voxel rim the threshold admits (accepted as it is), and fronts
        from that rim; returns (rim voxels, fronts started)."""
        acc = self.accepted()
        nb = (acc[:, None] + self.off6[None, :]).ravel()
        src = np.repeat(acc, len(self.off6))
        ok = (self.key[nb] < threshold) & (self.owner[nb] == 0)
        nb, src = nb[ok], src[ok]
        if nb.size == 0:
            return 0, 0
        rim, first = np.unique(nb, return_index=True)
        self.owner[rim] = self.owner[src[first]]
        # the fronts: what the threshold admits next to the rim, by 26-connected piece
        nb = (rim[:, None] + self.off6[None, :]).ravel()
        src = np.repeat(rim, len(self.off6))
        ok = (self.key[nb] < threshold) & (self.owner[nb] == 0)
        nb, src = nb[ok], src[ok]
        if nb.size == 0:
            return int(rim.size), 0
        seeds, first = np.unique(nb, return_index=True)
        owners = self.owner[src[first]]
        lab, n = self._components(seeds)
        starts = []
        for c in range(1, n + 1):
            sel = lab == c
            parent = self.fronts[int(owners[sel][0])]
            ref = parent.branch_size or parent.ref
            starts.append(self.add_front(parent.id, parent.generation, ref, [seeds[sel]], threshold,
                                    min_size=max(float(sel.sum()), self.floor),
                                    tested_from=1, split_from=1 + self.wave))
        self.run_round(starts)
        return int(rim.size), len(starts)
