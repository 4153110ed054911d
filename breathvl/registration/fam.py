"""FAM: the cost of a candidate pose given what one frame shows.

:class:`FrameObservation` is what perception extracted from a frame;
:class:`FamCost` evaluates the weighted FAM cost of SPEC.md at any batch of poses
(one render call per batch).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import Z_DEPTH_RESPONSE, DepthResponse, LandmarkDetection
from breathvl.registration.cost import (
    CostWeights,
    barrier_term,
    centerline_term,
    depth_term,
    landmark_term,
)
from breathvl.registration.depth_render import DepthRenderer
from breathvl.registration.options import check_depth_sampling

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FrameObservation:
    """What perception extracted from one frame.

    Attributes:
        depth: (h, w) relative depth on the renderer's grid (see :meth:`FamCost.observe`).
        landmarks: landmarks in the frame's pixels (already filtered by visibility ×
            consistency).
        landmark_points: (M, 3) the map's 3D landmark point of each of the M
            landmarks, mm.
        segments: the centerline segments near the search region (None = all).
        valid: (h, w) the grid cells the depth term compares (the field of view's,
            less the cells whose depth is not finite); None = all.
    """

    depth: NDArray[np.float32]
    landmarks: tuple[LandmarkDetection, ...] = field(default_factory=tuple)
    landmark_points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    segments: NDArray[np.bool_] | None = None
    valid: NDArray[np.bool_] | None = None


MIN_VALID_CELLS = 4
"""Fewest depth grid cells the depth term compares."""


def depth_grid(depth: NDArray[np.floating], shape: tuple[int, int],
               sampling: str = "area") -> NDArray[np.float32]:
    """An (H, W) relative depth map resampled to the registration grid ``shape``
    (h, w), float32; a map already at ``shape`` is returned as it is, so that
    resampling a grid again gives the same grid (what a remote registrar is sent).

    ``sampling`` (:data:`~breathvl.registration.options.DEPTH_SAMPLINGS`): ``area``,
    the mean over each cell (cv2.INTER_AREA); ``center``, the map bilinearly
    interpolated at each cell's centre (cv2.INTER_LINEAR), the point through which
    the renderer casts the cell's ray, so that a cell across a lumen's edge compares
    the depth along the same ray rather than a mean of the wall's and the lumen's.
    ValueError for another ``sampling``."""
    check_depth_sampling(sampling)
    d = np.asarray(depth, dtype=np.float32)
    if d.shape == tuple(shape):
        return d
    interpolation = cv2.INTER_AREA if sampling == "area" else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(d, (shape[1], shape[0]), interpolation=interpolation),
                      dtype=np.float32)


def fov_cells(fov: NDArray[np.bool_], shape: tuple[int, int]) -> NDArray[np.bool_]:
    """The cells of a depth grid of ``shape`` (h, w) that lie wholly inside a field
    of view ``fov`` ((H, W) bool at the camera's size): its INTER_AREA average is at
    least 0.99. ValueError when fewer than :data:`MIN_VALID_CELLS` are."""
    h, w = shape
    inside = cv2.resize(np.asarray(fov, dtype=np.float32), (w, h),
                        interpolation=cv2.INTER_AREA)
    valid = np.asarray(inside >= 0.99)
    if valid.sum() < MIN_VALID_CELLS:
        raise ValueError(f"the field of view leaves fewer than {MIN_VALID_CELLS} cells of "
                         f"the {w}x{h} depth grid")
    return valid


@dataclass(frozen=True)
class CostBreakdown:
    """Per-pose values of each term and the weighted total, all (N,)."""

    total: FloatArray
    depth: FloatArray
    landmarks: FloatArray
    centerline: FloatArray
    barrier: FloatArray


class FamCost:
    """The weighted FAM cost for one patient map and camera.

    Args:
        amap: the patient's airway map (mesh for depth, tree for centerline and
            landmark points).
        intrinsics: the scope's full-resolution camera.
        weights: term weights; a zero weight skips the term's computation.
        render_width: width of the depth grid, px.
        renderer: a ready renderer (then ``render_width`` and ``response`` are unused).
        response: what the depth estimator returns, rendered for the depth term.
        depth_sampling: how :meth:`observe` resamples a depth map to the grid
            (:func:`depth_grid`).
        fov: (H, W) bool at the camera's size, the scope's field of view: the depth
            term compares only the grid cells that lie wholly inside it (a real
            scope's black corners carry no depth; :func:`fov_cells`). None = the
            whole frame. Cells whose observed depth is not finite (NaN: how a remote
            caller marks the cells outside its field of view on the grid it sends)
            are left out too (:meth:`observe`).
    """

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics,
                 weights: CostWeights | None = None, render_width: int = 32,
                 renderer: DepthRenderer | None = None,
                 response: DepthResponse = Z_DEPTH_RESPONSE,
                 fov: NDArray[np.bool_] | None = None, depth_sampling: str = "area") -> None:
        self.depth_sampling = check_depth_sampling(depth_sampling)
        self.amap = amap
        self.intrinsics = intrinsics
        self.weights = weights or CostWeights()
        self.renderer = renderer or DepthRenderer(amap, intrinsics, width=render_width,
                                                  response=response)
        self.valid: NDArray[np.bool_] | None = None
        if fov is not None:
            if fov.shape != (intrinsics.height, intrinsics.width):
                raise ValueError(f"field of view is {fov.shape[1]}x{fov.shape[0]}, the "
                                 f"camera {intrinsics.width}x{intrinsics.height}")
            self.valid = fov_cells(fov, self.renderer.shape)

    def observe(self, depth_full: NDArray[np.floating],
                landmarks: Sequence[LandmarkDetection] = (),
                near: Pose | None = None, reach: float = 25.0) -> FrameObservation:
        """A FrameObservation from a full-resolution (H, W) relative depth map.

        Landmarks whose branch is not in the map, or has no landmark point, are
        dropped. With ``near``, the centerline term searches only the segments that
        can be closest to poses within ``reach`` mm of it. Grid cells whose depth is
        not finite are not compared (ValueError when fewer than
        :data:`MIN_VALID_CELLS` are left).
        """
        h, w = self.renderer.shape
        small = depth_grid(depth_full, (h, w), self.depth_sampling)
        valid = self.valid
        finite = np.isfinite(small)
        if not finite.all():
            valid = finite if valid is None else valid & finite
            if valid.sum() < MIN_VALID_CELLS:
                raise ValueError(f"the depth map has fewer than {MIN_VALID_CELLS} finite "
                                 f"cells (inside the field of view) on the {w}x{h} grid")
            small = np.where(finite, small, np.float32(1.0)).astype(np.float32)
        tree = self.amap.tree
        kept = tuple(d for d in landmarks if d.name in tree and tree[d.name].landmark is not None)
        segments = None
        if near is not None:
            gap = float(tree.closest(near.position[None, :]).distance[0])
            segments = tree.segments_near(near.position, 2.0 * reach + gap)
        points = np.array([tree[d.name].landmark for d in kept], dtype=np.float64).reshape(-1, 3)
        return FrameObservation(depth=small, landmarks=kept, landmark_points=points,
                                segments=segments, valid=valid)

    def evaluate(self, rotations: FloatArray, positions: FloatArray,
                 observation: FrameObservation) -> CostBreakdown:
        """Cost of N poses: (N, 3, 3) camera-to-world rotations, (N, 3) positions, mm."""
        rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        n = len(rot)
        w = self.weights
        zeros = np.zeros(n)
        l_depth = zeros
        if w.depth != 0:
            l_depth = depth_term(observation.depth, self.renderer.render(rot, pos),
                                 observation.valid)
        l_lmk = zeros
        if w.landmarks != 0 and observation.landmarks:
            l_lmk = landmark_term(rot, pos, self.intrinsics, observation.landmarks,
                                  observation.landmark_points)
        closest = None
        if w.centerline != 0 and w.barrier != 0:  # one search serves both terms
            closest = self.amap.tree.closest(pos, observation.segments)
        l_ctr = zeros
        if w.centerline != 0:
            l_ctr = centerline_term(rot, pos, self.amap.tree, segments=observation.segments,
                                    closest=closest)
        total = w.depth * l_depth + w.landmarks * l_lmk + w.centerline * l_ctr
        l_bar = zeros
        if w.barrier != 0:
            l_bar = barrier_term(pos, self.amap.tree, segments=observation.segments,
                                 closest=closest)
            total = total + w.barrier * l_bar
        return CostBreakdown(total=total, depth=l_depth, landmarks=l_lmk, centerline=l_ctr,
                             barrier=l_bar)
