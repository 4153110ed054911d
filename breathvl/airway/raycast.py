"""Ray casting against an airway mesh (Embree through embreex).

The BVH is built once per mesh; every call casts a whole batch of rays.
Coordinates are shifted to the mesh's bounding-box corner before they go to Embree
(single precision), so that CT coordinates far from the origin keep sub-micron
precision.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import trimesh
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def ray_lengths(d: FloatArray) -> FloatArray:
    """(N,) Euclidean lengths of (N, 3) vectors: ``np.linalg.norm(d, axis=1)`` bit for
    bit (the same sum, in the same order; tests/unit/test_depth_render.py), faster."""
    return np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])


class CastsRays(Protocol):
    """Anything with :meth:`RayCaster.cast` (also :class:`~breathvl.airway.
    deformable_raycast.DeformableRayCaster`)."""

    def cast(self, origins: FloatArray, directions: FloatArray
             ) -> tuple[FloatArray, NDArray[np.int64]]: ...


def z_depth_image(raycaster: CastsRays, position: FloatArray, rotation: FloatArray,
                  rays: FloatArray, width: int, height: int) -> NDArray[np.float32]:
    """(height, width) float32 z-depth (mm along the optical axis, 0 where no surface
    is hit) seen from a camera at ``position`` with camera-to-world ``rotation``.

    ``rays``: (height*width, 3) unit rays through the pixel centres in the camera frame
    (``Intrinsics.pixel_rays()``), row-major. What the renderer writes to depth.npz.
    """
    dist, _ = raycaster.cast(np.broadcast_to(position, rays.shape), rays @ rotation.T)
    z = np.where(np.isfinite(dist), dist * rays[:, 2], 0.0)
    return z.reshape(height, width).astype(np.float32)


class RayCaster:
    """First-hit queries on one triangle mesh (mm)."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh
        self._origin = np.asarray(mesh.vertices.min(axis=0), dtype=np.float64)
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene,
                     vertices=(np.asarray(mesh.vertices) - self._origin).astype(np.float32),
                     indices=np.asarray(mesh.faces).astype(np.int32))
        self._face_normals = np.asarray(mesh.face_normals, dtype=np.float64)

    def cast(self, origins: FloatArray, directions: FloatArray
             ) -> tuple[FloatArray, NDArray[np.int64]]:
        """Distance to the first hit along each ray.

        Args:
            origins: (N, 3) ray origins, mm.
            directions: (N, 3) ray directions (need not be unit length).
        Returns:
            (N,) float64 distance in mm along the *unit* direction (inf where no hit),
            (N,) int64 index of the face hit (-1 where none).
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        d = d / np.maximum(ray_lengths(d), 1e-12)[:, None]
        if len(o) != len(d):
            raise ValueError(f"{len(o)} origins for {len(d)} directions")
        if len(o) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        res = self._scene.run((o - self._origin).astype(np.float32), d.astype(np.float32),
                              output=1)
        prim = np.asarray(res["primID"], dtype=np.int64)
        dist = np.where(prim >= 0, np.asarray(res["tfar"], dtype=np.float64), np.inf)
        return dist, prim

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        """(N,) True where a point lies inside the closed mesh.

        Three rays per point in fixed, non-axis-aligned directions; a ray that first
        hits a face from its back side (outward normals) starts inside. Majority vote.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dirs = np.array([[0.5773, 0.5774, 0.5773], [-0.7071, 0.3162, 0.6325],
                         [0.2673, -0.8018, -0.5345]])
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        votes = np.zeros(len(p), dtype=np.int64)
        for d in dirs:
            dd = np.broadcast_to(d, p.shape)
            dist, prim = self.cast(p, dd)
            hit = prim >= 0
            inside = np.zeros(len(p), dtype=bool)
            inside[hit] = np.einsum("ij,j->i", self._face_normals[prim[hit]], d) > 0
            votes += inside
        return votes >= 2

    def visible(self, origin: FloatArray, targets: FloatArray, tolerance: float = 0.05
                ) -> NDArray[np.bool_]:
        """(N,) True where the segment from ``origin`` (3,) to each of (N, 3) targets
        crosses no surface (the first hit is farther than the target, minus a
        tolerance of ``tolerance`` mm)."""
        t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origin, dtype=np.float64).reshape(1, 3), t.shape)
        d = t - o
        length = np.linalg.norm(d, axis=1)
        dist, _ = self.cast(o, d)
        return dist >= length - tolerance
