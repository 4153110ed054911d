"""The centerline tree of an airway volume: skeleton, branch graph, tree.

Construction (:func:`centerline_tree`, parameters in :class:`SkeletonSettings`;
the numbers in brackets are the defaults). This module runs the steps; the graph
and its extraction (step 2) are in :mod:`.skeleton_graph`, the topology edits
(steps 3, 5-7) in :mod:`.graph_topology`, the point moves (steps 4, 8, 10) in
:mod:`.graph_geometry`, the polylines and branches (steps 9, 11) in
:mod:`.branch_polylines`:

1. Skeleton: ``skimage.morphology.skeletonize`` (3-D thinning, Lee 1994) of the
   mask; the 26-connected skeleton component with the most voxels is kept.
2. Branch graph: skeleton voxels with one neighbour are end nodes, 26-connected
   clusters of voxels with three or more neighbours are junction nodes (at the
   cluster's mean position), and the chains of two-neighbour voxels between nodes
   are edges. Every point carries ``dt``, its distance to the nearest background
   voxel centre (mm; :class:`BackgroundDistance`), the lumen radius there; a
   junction's ``dt`` is the largest in its cluster (its inscribed sphere).
3. Loops (branches that touch make handles): the maximum spanning tree of the
   branch graph with each edge weighted by its neck (smallest interior ``dt``), so
   each loop is broken at its narrowest edge, which is cut in two at its
   narrowest point (both halves stay, as leaf edges).
4. Tips: thinning erodes a tube's end by up to a radius; each end node moves
   forward along its edge's direction to the centre of the lumen's end cap (where
   the lumen ahead is as long as the tip's ``dt``); the ends of a cut loop stay.
5. Spurs: a leaf edge shorter than ``spur_factor`` [1.5] times its junction's
   ``dt`` is a wall bump, not a branch: all such edges at a junction are removed
   at once (when every edge there qualifies, the longest stays), junctions left
   with two edges are dissolved (their edges joined), repeatedly until none is
   left.
6. Root, the trachea's upper end: each end node's bulk is its edge's length times
   its median ``dt`` squared (the trachea's is larger than any other end branch's
   by length and width). Without an orientation the root is the bulkiest end
   node; with one (RAS or LPS, +z superior in both) the most superior end node
   whose bulk is at least ``root_bulk_ratio`` [0.25] of the largest.
7. Close bifurcations: an internal edge shorter than ``merge_factor`` [1.5] times
   the larger ``dt`` of its two junctions is contracted (shortest first,
   repeatedly) into one multifurcation at their mean position.
8. Bifurcation points: the skeleton's junction lies distal to where the branch
   axes meet; each junction moves to the least-squares meeting point of its
   edges' straight axes (see
   :func:`~breathvl.airway.build.graph_geometry.refine_bifurcations`).
9. Polylines: every edge is resampled every ``step`` mm [two voxels] and smoothed
   (Gaussian, sigma ``smooth`` mm [1.5 voxels]) with its ends pinned, so every
   child starts exactly at its parent's last point.
10. With a surface (``inside``): each leaf is cut before its first point outside
    the surface (smoothing rounds thin branches' ends and closes the lumen where
    it is under a voxel wide), and spurs are pruned again (the root's edge never).
11. Branches, proximal -> distal, in the volume's world frame (mm): radii are the
    distance to the background at each final point, held at the value just
    outside a bifurcation's sphere (within its junction's ``dt``) and over a
    leaf's tip cap (its last median radius), median-filtered over three points.
    Names are hierarchical, no anatomy (as :mod:`breathvl.airway.polylines`): the
    root is ``B``, its children ``B.1``, ``B.2``, ... ordered by the number of
    leaves below them (most first), then by length (longest first). Generation =
    depth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from breathvl.airway.build.branch_polylines import emit_tree, smooth_edges
from breathvl.airway.build.graph_geometry import clip_tips, extend_tips, refine_bifurcations
from breathvl.airway.build.graph_topology import choose_root, cut_loops, merge_close, prune_spurs
from breathvl.airway.build.skeleton_graph import (
    FloatArray,
    IntArray,
    build_graph,
    skeleton_adjacency,
)
from breathvl.airway.build.volume import AirwayVolume
from breathvl.airway.tree import CenterlineTree
from breathvl.errors import InvalidAirwayMap


@dataclass(frozen=True)
class SkeletonSettings:
    """Parameters of :func:`centerline_tree` (see the module docstring).

    Attributes:
        spur_factor: leaf edges shorter than this times their junction's radius are
            pruned.
        merge_factor: internal edges shorter than this times the larger radius of
            their junctions are contracted into one multifurcation.
        root_bulk_ratio: with a known orientation, root candidates are end nodes
            whose end branch has at least this fraction of the largest bulk.
        step: resampling step of the branch polylines, mm (None: twice the mean
            voxel size).
        smooth: Gaussian smoothing of the polylines, sigma in mm (None: 1.5 voxels).
    """

    spur_factor: float = 1.5
    merge_factor: float = 1.5
    root_bulk_ratio: float = 0.25
    step: float | None = None
    smooth: float | None = None


@dataclass
class SkeletonReport:
    """What :func:`centerline_tree` found and did (counts, seconds)."""

    skeleton_voxels: int = 0
    skeleton_components: int = 0
    nodes: int = 0
    edges: int = 0
    loops_cut: int = 0
    tips_extended: int = 0
    tips_clipped: int = 0
    spurs_pruned: int = 0
    bifurcations_merged: int = 0
    bifurcations_moved: int = 0
    branches: int = 0
    root: list[float] = field(default_factory=list)
    root_rule: str = ""
    seconds: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def skeleton_voxels(vol: AirwayVolume) -> IntArray:
    """(P, 3) voxel indices of the mask's 3-D skeleton (scikit-image thinning)."""
    from skimage.morphology import skeletonize

    return np.argwhere(skeletonize(vol.mask))


class BackgroundDistance:
    """Distance from world points to the nearest background voxel centre, mm.

    Exact for points at lumen voxel centres (the nearest background voxel always
    touches the lumen, so only the background voxels 26-adjacent to it are kept);
    for a lumen voxelized at centres it is the distance to the wall within a few
    hundredths of a voxel on a tube's axis, so it serves as the lumen radius there.
    """

    def __init__(self, vol: AirwayVolume) -> None:
        from scipy import ndimage

        m = vol.mask
        grown = ndimage.maximum_filter(m.view(np.uint8), size=3, mode="constant") > 0
        shell = grown & ~m  # the 26-neighbours of the lumen
        bg = np.argwhere(shell)
        if len(bg) == 0:
            raise InvalidAirwayMap("the mask fills its whole grid: no background around it")
        self._kd = cKDTree(vol.to_world(bg))

    def __call__(self, points: FloatArray) -> FloatArray:
        d, _ = self._kd.query(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return np.asarray(d, dtype=np.float64)


def centerline_tree(vol: AirwayVolume, settings: SkeletonSettings | None = None,
                    inside: Callable[[FloatArray], NDArray[np.bool_]] | None = None,
                    skeleton: IntArray | None = None,
                    distance: BackgroundDistance | None = None
                    ) -> tuple[CenterlineTree, SkeletonReport]:
    """The unnamed centerline tree of a (cleaned) airway volume, in its world
    frame (mm), with hierarchical placeholder names; see the module docstring.

    Args:
        vol: the airway volume (cleaned: one component).
        settings: parameters (:class:`SkeletonSettings`).
        inside: the lumen test of the surface that goes with the tree ((N, 3) mm ->
            (N,) bool, e.g. ``RayCaster(mesh).contains``); when given, end
            branches are cut back to it (step 10) and spurs pruned again.
        skeleton: the mask's :func:`skeleton_voxels`, when already computed.
        distance: the mask's :class:`BackgroundDistance`, when already built.

    Returns:
        The tree (orientation from the volume) and a report of what was found.

    Raises:
        InvalidAirwayMap: an empty mask, a skeleton without a branch point (no
            tree-like component).
    """
    cfg = settings or SkeletonSettings()
    rep = SkeletonReport()
    t0 = time.perf_counter()
    if not vol.mask.any():
        raise InvalidAirwayMap(f"{vol.source or 'segmentation'}: the mask has no lumen voxel")
    ijk = skeleton_voxels(vol) if skeleton is None else np.asarray(skeleton, dtype=np.int64)
    rep.skeleton_voxels = len(ijk)
    rep.seconds["skeletonize"] = time.perf_counter() - t0
    if len(ijk) < 2:
        raise InvalidAirwayMap(f"{vol.source or 'segmentation'}: the skeleton has "
                               f"{len(ijk)} voxel(s): no tree-like component")
    t1 = time.perf_counter()
    adj = skeleton_adjacency(ijk, vol.mask.shape)
    n_comp, lab = connected_components(adj, directed=False)
    rep.skeleton_components = int(n_comp)
    keep = np.flatnonzero(lab == np.argmax(np.bincount(lab)))
    ijk = ijk[keep]
    adj = adj[keep][:, keep]
    world = vol.to_world(ijk)
    radius_at = BackgroundDistance(vol) if distance is None else distance
    dt = radius_at(world)
    spacing = vol.spacing
    g = build_graph(world, dt, adj)
    rep.nodes, rep.edges = len(g.inc), len(g.edges)
    rep.loops_cut = cut_loops(g)
    rep.tips_extended = extend_tips(g, vol)
    rep.spurs_pruned = prune_spurs(g, cfg.spur_factor)
    if not any(g.degree(n) >= 3 for n in g.inc):
        raise InvalidAirwayMap(
            f"{vol.source or 'segmentation'}: the airway skeleton has no bifurcation "
            f"(one tube of {sum(e.length for e in g.edges.values()):.1f} mm after pruning "
            "spurs): no tree-like component; is this an airway segmentation?")
    root, rep.root_rule = choose_root(g, vol.orientation, cfg.root_bulk_ratio)
    rep.root = [float(x) for x in g.pos[root]]
    rep.bifurcations_merged = merge_close(g, cfg.merge_factor)
    rep.bifurcations_moved = refine_bifurcations(g, vol)
    step = cfg.step if cfg.step is not None else 2.0 * float(np.mean(spacing))
    sigma = cfg.smooth if cfg.smooth is not None else 1.5 * float(np.mean(spacing))
    smooth_edges(g, step, sigma)
    if inside is not None:
        rep.tips_clipped = clip_tips(g, inside, root)
        rep.spurs_pruned += prune_spurs(g, cfg.spur_factor, keep=frozenset({root}))
        if root not in g.inc or g.degree(root) != 1:
            raise InvalidAirwayMap("the trachea's end lies outside the airway surface: "
                                   "the surface does not belong to this volume")
    rep.seconds["graph"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    tree = emit_tree(g, root, radius_at, 0.5 * float(spacing.min()), vol.orientation)
    rep.branches = len(tree)
    rep.seconds["branches"] = time.perf_counter() - t2
    return tree, rep
