"""Surface of a centerline tree: signed distance of tapered capsules, meshed.

Each polyline segment is a capsule whose radius varies linearly along it; a
branch is the hard union (min) of its segments, and branches are joined with a
polynomial smooth union (blend width ``blend`` mm) so bifurcations are rounded
like real carinae. The field is evaluated only inside each capsule's padded
bounding box, meshed with marching cubes, Taubin-smoothed and decimated with
fast-simplification. The result is one watertight component with outward normals
(lumen inside, positive volume).
"""

from __future__ import annotations

import numpy as np
import trimesh
from numpy.typing import NDArray
from skimage.measure import marching_cubes

from breathvl.airway.tree import CenterlineTree
from breathvl.errors import InvalidAirwayMap
from breathvl.progress import progress_bar

FloatArray = NDArray[np.float64]


def _capsule_sdf(q: FloatArray, a: FloatArray, b: FloatArray, ra: float, rb: float) -> FloatArray:
    """Approximate signed distance of points (..., 3) to a linearly tapered capsule."""
    ab = b - a
    L2 = float(np.dot(ab, ab))  # noqa: N806
    t = np.clip(((q - a) @ ab) / max(L2, 1e-12), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(q - closest, axis=-1) - (ra + (rb - ra) * t)


def _smooth_min(a: FloatArray, b: FloatArray, k: float) -> FloatArray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def tree_sdf_grid(tree: CenterlineTree, voxel_size: float, blend: float = 1.2,
                  progress: bool = False) -> tuple[NDArray[np.float32], FloatArray]:
    """Signed distance (mm, negative inside the lumen) sampled on a regular grid.

    Returns:
        (X, Y, Z) float32 grid and the (3,) world position of voxel (0, 0, 0), mm.
    """
    rmax = max(float(b.radii.max()) for b in tree)
    pad = rmax + 3 * voxel_size + blend
    lo, hi = tree.bounds()
    origin = lo - pad
    shape = np.ceil((hi + pad - origin) / voxel_size).astype(int) + 1
    if np.prod(shape) > 400_000_000:
        raise InvalidAirwayMap(f"surface grid of {shape.tolist()} voxels is too large; "
                               "raise voxel_size or check the units of the tree")
    far = np.float32(pad * 4)
    field = np.full(tuple(shape), far, dtype=np.float32)
    for branch in progress_bar(list(tree), desc="surface", unit="branch", disable=not progress,
                               leave=False):
        p, r = branch.points, branch.radii
        blo = np.floor((p.min(axis=0) - r.max() - blend - 2 * voxel_size - origin)
                       / voxel_size).astype(int)
        bhi = np.ceil((p.max(axis=0) + r.max() + blend + 2 * voxel_size - origin)
                      / voxel_size).astype(int) + 1
        blo, bhi = np.maximum(blo, 0), np.minimum(bhi, shape)
        axes = [origin[k] + voxel_size * np.arange(blo[k], bhi[k]) for k in range(3)]
        q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        local = np.full(q.shape[:3], far, dtype=np.float64)
        for i in range(len(p) - 1):
            np.minimum(local, _capsule_sdf(q, p[i], p[i + 1], r[i], r[i + 1]), out=local)
        sl = tuple(slice(blo[k], bhi[k]) for k in range(3))
        field[sl] = _smooth_min(field[sl].astype(np.float64), local, blend).astype(np.float32)
    return field, origin


def surface_from_tree(tree: CenterlineTree, voxel_size: float = 0.45,
                      target_faces: int = 120_000, smoothing_iterations: int = 10,
                      progress: bool = False) -> trimesh.Trimesh:
    """A watertight, smooth airway surface (mm, outward normals) around ``tree``."""
    import fast_simplification

    field, origin = tree_sdf_grid(tree, voxel_size, progress=progress)
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(voxel_size,) * 3,
                                        allow_degenerate=False)
    mesh = trimesh.Trimesh(verts + origin, faces, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=smoothing_iterations)
    if len(mesh.faces) > target_faces:
        # lower aggressiveness keeps the surface manifold more often; take the first
        # decimation that stays one closed, consistently wound component
        for agg in (5, 3, 1):
            v, f = fast_simplification.simplify(
                np.asarray(mesh.vertices, dtype=np.float32),
                np.asarray(mesh.faces, dtype=np.int32),
                target_reduction=1.0 - target_faces / len(mesh.faces), agg=agg)
            decimated = trimesh.Trimesh(v.astype(np.float64), f, process=True)
            if (decimated.is_watertight and decimated.is_winding_consistent
                    and len(decimated.split(only_watertight=False)) == 1):
                mesh = decimated
                break
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.is_watertight:
        raise InvalidAirwayMap("phantom surface is not watertight after meshing; "
                               "try a smaller voxel_size")
    return mesh
