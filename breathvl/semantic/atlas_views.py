"""The atlas's views and what they store, as pure functions of the map and the
settings (:mod:`breathvl.semantic.atlas` builds and matches the atlas with them).

- :func:`view_poses`: where the views are placed (along every centerline, with
  lateral offsets and tilted directions) and how each is labelled (the nearest
  centerline point, :func:`nearest_centerline`, as the ground truth labels frames);
- :func:`polar_grid`: the rays of a view, a polar grid about the principal point
  (a roll about the optical axis is a cyclic shift along the angle);
- :func:`describe`: the descriptor of relative depth sampled at those rays (clipped,
  zero-mean log);
- :func:`angular_spectrum`: its roll-invariant angular Fourier magnitudes (the
  pruning bound).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from breathvl.airway.landmarks import densify
from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import CenterlineTree
from breathvl.geometry import Intrinsics

FloatArray = NDArray[np.float64]


def view_poses(amap: AirwayMap, spacing: float, min_per_branch: int,
               lateral: Sequence[float], lateral_azimuths: int, tilt_deg: Sequence[float],
               tilt_azimuths: int
               ) -> tuple[FloatArray, FloatArray, NDArray[np.int64], FloatArray]:
    """Every atlas view: (N, 3, 3) rotations at roll 0 (camera to CT, columns x, y,
    z), (N, 3) positions (mm, CT frame), (N,) branch index (order of ``tree.names``)
    and (N,) insertion depth p of the nearest centerline point (the labelling rule of
    the ground truth).

    Points every ``spacing`` mm along each centerline (at least ``min_per_branch``),
    at each the centerline point and ``lateral_azimuths`` offsets per fraction of the
    local radius in ``lateral``, positions outside the lumen dropped; at each
    position the tangent and ``tilt_azimuths`` directions per tilt in ``tilt_deg``
    (degrees). See :class:`~breathvl.semantic.atlas.AtlasSettings`.
    """
    tree = amap.tree
    pts, tans, rads = [], [], []
    for b in tree:
        n = max(min_per_branch, int(round(b.length / spacing)))
        ps = (np.arange(n) + 0.5) / n
        pts.append(tree.point_at_depth(b.name, ps))
        tans.append(tree.tangent_at_depth(b.name, ps))
        rads.append(tree.radius_at_depth(b.name, ps))
    x, t, r = np.concatenate(pts), np.concatenate(tans), np.concatenate(rads)
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.where((np.abs(t[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    u = np.cross(t, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(t, u)
    # directions in the local (t, u, v) frame: the tangent, then staggered tilt rings
    local_dirs = [(1.0, 0.0, 0.0)]
    for j, deg in enumerate(tilt_deg):
        tilt = np.deg2rad(deg)
        for k in range(tilt_azimuths):
            phi = 2.0 * np.pi * (k + 0.5 * j) / tilt_azimuths
            local_dirs.append((np.cos(tilt), np.sin(tilt) * np.cos(phi),
                               np.sin(tilt) * np.sin(phi)))
    local_offsets = [(0.0, 0.0)]  # in radii, in the (u, v) plane
    for frac in lateral:
        for k in range(lateral_azimuths):
            phi = 2.0 * np.pi * k / lateral_azimuths
            local_offsets.append((frac * np.cos(phi), frac * np.sin(phi)))
    ld = np.asarray(local_dirs)       # (K, 3)
    lo = np.asarray(local_offsets)    # (L, 2)
    fwd = (ld[None, :, 0, None] * t[:, None] + ld[None, :, 1, None] * u[:, None]
           + ld[None, :, 2, None] * v[:, None])                        # (M, K, 3)
    off = ((lo[None, :, 0, None] * u[:, None] + lo[None, :, 1, None] * v[:, None])
           * r[:, None, None])                                          # (M, L, 3)
    n_dirs, n_offs = len(ld), len(lo)
    places = (x[:, None] + off).reshape(-1, 3)                          # (M * L, 3)
    # label every place as the ground truth labels frames (nearest centerline),
    # and drop places outside the lumen (offsets at narrowings and bends)
    place_branch, place_depth = nearest_centerline(tree, places)
    keep = amap.contains(places)
    place_branch, place_depth = place_branch[keep], place_depth[keep]
    place_up = np.repeat(u, n_offs, axis=0)[keep]
    place_fwd = np.repeat(fwd, n_offs, axis=0)[keep]                    # (P, K, 3)
    places = places[keep]
    z = place_fwd.reshape(-1, 3)
    up = np.repeat(place_up, n_dirs, axis=0)
    y = -(up - np.sum(up * z, axis=1, keepdims=True) * z)   # image-down = -up
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    rot = np.stack([np.cross(y, z), y, z], axis=2)             # columns x, y, z
    return (rot, np.repeat(places, n_dirs, axis=0), np.repeat(place_branch, n_dirs),
            np.repeat(place_depth, n_dirs))


def nearest_centerline(tree: CenterlineTree, points: FloatArray, step: float = 0.2
                       ) -> tuple[NDArray[np.int64], FloatArray]:
    """(branch index, insertion depth p) of the nearest centerline point of each of
    (N, 3) points, as :meth:`CenterlineTree.locate` (to within ``step`` / 2 mm)
    but through a k-d tree of the centerlines sampled every ``step`` mm."""
    samples, branch, depth = [], [], []
    for i, b in enumerate(tree):
        pts, s = densify(b, step)
        samples.append(pts)
        branch.append(np.full(len(pts), i, dtype=np.int64))
        depth.append(s / max(s[-1], 1e-12))
    _, j = cKDTree(np.concatenate(samples)).query(points)
    return np.concatenate(branch)[j], np.concatenate(depth)[j]


def polar_grid(intr: Intrinsics, rings: int, angles: int, distorted: bool,
               max_radius_px: float | None = None
               ) -> tuple[FloatArray, tuple[NDArray[np.float32], NDArray[np.float32]]]:
    """The polar grid of the descriptor about the principal point, inside the
    inscribed circle of the image (and within ``max_radius_px`` of the principal
    point when given: a real scope's field of view), ring-major (ring r, angle a at
    r * angles + a).

    Returns (D, 3) unit camera-frame rays (undistorted pinhole) and the OpenCV remap
    coordinates, two (rings, angles) float32, of where they land in the estimator's
    map: the distorted frame when ``distorted``, else the pinhole image."""
    radius = 0.95 * min(intr.cx, intr.width - intr.cx, intr.cy, intr.height - intr.cy)
    if max_radius_px is not None:
        if not max_radius_px > 0:
            raise ValueError(f"max_radius_px must be > 0, got {max_radius_px}")
        radius = min(radius, 0.95 * max_radius_px)
    r = radius * (np.arange(rings) + 0.5) / rings
    a = 2.0 * np.pi * np.arange(angles) / angles
    x = (r[:, None] * np.cos(a)[None, :]).ravel() / intr.fx
    y = (r[:, None] * np.sin(a)[None, :]).ravel() / intr.fy
    rays = np.stack([x, y, np.ones_like(x)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if distorted:
        uv, _ = intr.project(rays)
    else:
        uv = np.stack([intr.fx * x + intr.cx, intr.fy * y + intr.cy], axis=1)
    # OpenCV puts pixel centres at integers; ours have the image corner at 0
    mx = (uv[:, 0] - 0.5).reshape(rings, angles).astype(np.float32)
    my = (uv[:, 1] - 0.5).reshape(rings, angles).astype(np.float32)
    return rays, (mx, my)


def describe(samples: NDArray[np.floating[Any]], max_depth_ratio: float
             ) -> tuple[FloatArray, FloatArray]:
    """(N, D) positive relative depth at the polar rays (any scale per row) ->
    (N, D) descriptors (log, clipped at ``log(max_depth_ratio)`` above the row's
    minimum, zero-mean) and their (N,) std."""
    logz = np.log(np.maximum(np.asarray(samples, dtype=np.float64), 1e-9))
    logz = np.minimum(logz, logz.min(axis=1, keepdims=True)
                      + np.log(max_depth_ratio))
    logz -= logz.mean(axis=1, keepdims=True)
    return logz, logz.std(axis=1)

def angular_spectrum(desc: NDArray[np.floating[Any]], rings: int, angles: int) -> FloatArray:
    """(N, rings * angles) descriptors (ring-major) -> (N, rings * (angles // 2 + 1))
    angular Fourier magnitudes, weighted so that Euclidean distances equal
    Parseval's: a roll-invariant lower bound of the descriptors' distance at their
    best roll."""
    mag = np.abs(np.fft.rfft(desc.reshape(len(desc), rings, angles), axis=2))
    w = np.full(angles // 2 + 1, 2.0)
    w[0] = 1.0
    if angles % 2 == 0:
        w[-1] = 1.0
    return (mag * np.sqrt(w / angles)).reshape(len(desc), -1)
