"""Depth maps of a patient's airway at a batch of candidate camera poses.

All rays of all poses of a batch go to Embree in one call (the BVH is the map's,
built once per map). The renderer works at a low resolution of its own: an
undistorted pinhole camera with the scope's field of view.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose, rotate_rays
from breathvl.perception.base import Z_DEPTH_RESPONSE, DepthResponse, response_along_rays

FloatArray = NDArray[np.float64]


class DepthRenderer:
    """Depth of the airway wall, as a depth estimator would see it.

    By default z-depth (distance along the optical axis, mm); with a
    :class:`~breathvl.perception.base.DepthResponse` the quantity that estimator
    returns (e.g. the shading estimator's d^0.8 · cos(incidence)^-0.32), so that a
    rendered map and an estimate differ only by scale.

    Args:
        amap: the patient's map; its ``raycaster`` BVH is reused.
        intrinsics: the scope's camera (full resolution).
        width: render width, px; the height keeps the aspect ratio unless given.
        max_depth: depth given to rays that hit nothing (a lumen seen through an
            open end of the mesh) and the cap on every depth, mm.
        threads: a batch of several poses is split over this many threads (Embree
            releases the GIL while it traces).
        response: what to render (default z-depth).
    """

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, width: int = 32,
                 height: int | None = None, max_depth: float = 120.0,
                 threads: int = 1, response: DepthResponse = Z_DEPTH_RESPONSE) -> None:
        if width < 2:
            raise ValueError(f"render width must be at least 2 px, got {width}")
        h = height if height is not None else max(2, round(width * intrinsics.height
                                                          / intrinsics.width))
        self.amap = amap
        self.intrinsics = intrinsics.resized(width, h)
        self.max_depth = float(max_depth)
        self.rays = self.intrinsics.pixel_rays()   # (h*w, 3) unit, camera frame
        self._depth_cap = self.max_depth / self.rays[:, 2]   # (h*w,) distance at max_depth
        self._raycaster = amap.raycaster
        self.threads = max(1, int(threads))
        self.response = DepthResponse(*(float(v) for v in response))
        self._normals = np.asarray(amap.mesh.face_normals, dtype=np.float64)
        self._pool: ThreadPoolExecutor | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of every rendered map."""
        return self.intrinsics.height, self.intrinsics.width

    def render(self, rotations: FloatArray, positions: FloatArray) -> NDArray[np.float32]:
        """Depth at N poses given as arrays.

        Args:
            rotations: (N, 3, 3) camera-to-world rotations.
            positions: (N, 3) camera centres, mm, CT frame.
        Returns:
            (N, h, w) float32: z-depth, mm, in (0, max_depth] (rays that leave the
            mesh count as max_depth along the axis); or the response's quantity.
        """
        rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        if self.threads > 1 and len(rot) >= 2 * self.threads:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="depth-render")
            chunks = np.array_split(np.arange(len(rot)), self.threads)
            parts = list(self._pool.map(lambda idx: self._render(rot[idx], pos[idx]), chunks))
            return np.concatenate(parts, axis=0)
        return self._render(rot, pos)

    def _render(self, rot: FloatArray, pos: FloatArray) -> NDArray[np.float32]:
        n, m = len(rot), len(self.rays)
        dirs = rotate_rays(rot, self.rays).reshape(-1, 3)
        origins = np.repeat(pos, m, axis=0)
        dist, prim = self._raycaster.cast(origins, dirs)
        dist = np.minimum(dist.reshape(n, m), self._depth_cap).reshape(-1)
        q = response_along_rays(self.response, dist, dirs, prim, self._normals,
                                np.tile(self.rays[:, 2], n))
        h, w = self.shape
        return q.reshape(n, h, w).astype(np.float32)

    def render_poses(self, poses: Sequence[Pose]) -> NDArray[np.float32]:
        """Depth at each of ``poses``: (N, h, w) float32, mm."""
        if not poses:
            h, w = self.shape
            return np.zeros((0, h, w), dtype=np.float32)
        return self.render(np.stack([p.rotation for p in poses]),
                           np.stack([p.position for p in poses]))
