"""The FAM cost of SPEC.md, one function per term, all vectorized over N poses.

``L(s) = w_depth·L_depth + w_lmk·L_lmk + w_ctr·L_ctr`` with default weights
0.5, 0.1, 1.0 (the paper's). Choices the paper leaves open, made here:

- ``L_depth = 1 − NCC`` is computed between the *logarithms* of the estimated and
  the rendered depth on the renderer's low-resolution grid. NCC is invariant to the
  unknown scale either way; in log space a far lumen (depth 100 mm against a wall
  at 5 mm) does not dominate the correlation, and the shading estimate's error is
  closer to multiplicative than additive.
- ``L_lmk`` is the mean image distance between each detected landmark and the
  projection of its branch's 3D landmark point at pose ``s``, divided by
  ``min(H, W)`` of the frame, so that the weight means the same at any
  resolution (the paper's 0.1 on pixel distances is 0.1·min(H, W) on this scale).
  A landmark behind the camera costs ``behind_penalty``.
- ``L_ctr`` is the sum of the negative log-likelihoods of two zero-mean Gaussians
  (constants dropped): ``d²/(2σ1²) + φ²/(2σ2²)``, d the distance from the camera
  centre to the nearest centerline, φ the angle between the optical axis and the
  distal tangent there, σ1 = r/2 (r the lumen radius there), σ2 = π/6.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.tree import CenterlineTree, ClosestPoints
from breathvl.geometry import Intrinsics
from breathvl.perception.base import LandmarkDetection

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CostWeights:
    """Weights of the FAM terms (SPEC.md: 0.5, 0.1, 1.0), and of the lumen barrier
    (:func:`barrier_term`; not in the paper: 0 = off)."""

    depth: float = 0.5
    landmarks: float = 0.1
    centerline: float = 1.0
    barrier: float = 0.0

    @staticmethod
    def depth_only() -> CostWeights:
        """The Depth-Reg baseline: the depth term alone."""
        return CostWeights(depth=0.5, landmarks=0.0, centerline=0.0)


def log_depth(depth: NDArray[np.floating], floor: float = 1e-3) -> NDArray[np.float64]:
    """Natural log of depth maps, floored at ``floor`` (same units as ``depth``)."""
    return np.log(np.maximum(np.asarray(depth, dtype=np.float64), floor))


def depth_term(estimated: NDArray[np.floating], rendered: NDArray[np.floating],
               valid: NDArray[np.bool_] | None = None) -> FloatArray:
    """``1 − NCC(log z, log z̄)`` for each rendered map.

    Args:
        estimated: (h, w) relative depth from the frame, any positive scale.
        rendered: (N, h, w) depth rendered at N poses, mm.
        valid: (h, w) the grid cells that count (the scope's field of view); None =
            all.
    Returns:
        (N,) in [0, 2]; 0 = same shape up to scale. A constant map (no structure)
        gives 1.
    """
    a = log_depth(estimated).ravel()
    b = log_depth(rendered).reshape(len(rendered), -1)
    if valid is not None:
        keep = np.asarray(valid, dtype=bool).ravel()
        a, b = a[keep], b[:, keep]
    a = a - a.mean()
    b = b - b.mean(axis=1, keepdims=True)
    na = np.sqrt((a * a).sum())
    nb = np.sqrt((b * b).sum(axis=1))
    ncc = (b @ a) / np.maximum(na * nb, 1e-12)
    ncc = np.where((na > 1e-9) & (nb > 1e-9), ncc, 0.0)
    return 1.0 - ncc


def landmark_term(rotations: FloatArray, positions: FloatArray, intrinsics: Intrinsics,
                  detections: Sequence[LandmarkDetection], points: FloatArray,
                  behind_penalty: float = 1.0) -> FloatArray:
    """Mean normalized reprojection distance of the detected landmarks.

    Args:
        rotations, positions: (N, 3, 3) and (N, 3) camera-to-world poses, mm.
        intrinsics: the frame's camera (detections are in its distorted pixels).
        detections: M landmarks found in the frame.
        points: (M, 3) the map's 3D landmark point of each detection's branch, mm.
        behind_penalty: cost of a landmark behind the camera at a pose.
    Returns:
        (N,) mean over detections of ‖uv(s) − uv_det‖ / min(H, W); zeros when M = 0.
    """
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    m = len(detections)
    if m == 0:
        return np.zeros(len(rot))
    pts = np.asarray(points, dtype=np.float64).reshape(m, 3)
    det = np.array([[d.x, d.y] for d in detections])
    # world -> camera: R^T (p - t), for every pose and point
    cam = np.einsum("nji,nmj->nmi", rot, pts[None, :, :] - pos[:, None, :])
    uv, front = intrinsics.project(cam.reshape(-1, 3))
    dist = np.linalg.norm(uv.reshape(len(rot), m, 2) - det[None], axis=2)
    dist = dist / min(intrinsics.width, intrinsics.height)
    dist = np.where(front.reshape(len(rot), m), dist, behind_penalty)
    return np.asarray(dist.mean(axis=1))


def centerline_term(rotations: FloatArray, positions: FloatArray, tree: CenterlineTree,
                    sigma_angle: float = np.pi / 6, radius_fraction: float = 0.5,
                    segments: NDArray[np.bool_] | None = None,
                    closest: ClosestPoints | None = None) -> FloatArray:
    """``d²/(2σ1²) + φ²/(2σ2²)`` for N poses (σ1 = radius_fraction · r).

    Args:
        rotations, positions: (N, 3, 3) and (N, 3) camera-to-world poses, mm.
        tree: the centerline tree; the nearest centerline point is used.
        segments: optional search restriction (:meth:`CenterlineTree.segments_near`).
        closest: the positions' closest centerline points, when already known.
    Returns:
        (N,) dimensionless.
    """
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    c = closest if closest is not None else tree.closest(pos, segments)
    sigma_d = np.maximum(radius_fraction * c.radius, 1e-3)
    forward = rot[:, :, 2]
    cos_phi = np.clip(np.einsum("ni,ni->n", forward, c.tangent), -1.0, 1.0)
    phi = np.arccos(cos_phi)
    return np.asarray(c.distance ** 2 / (2 * sigma_d ** 2) + phi ** 2 / (2 * sigma_angle ** 2))


def barrier_term(positions: FloatArray, tree: CenterlineTree, margin: float = 0.85,
                 segments: NDArray[np.bool_] | None = None,
                 closest: ClosestPoints | None = None) -> FloatArray:
    """A barrier against leaving the airway: ``max(0, d / r − margin)²`` for N camera
    positions, d the distance to the nearest centerline and r the lumen radius there
    (0 well inside the lumen, growing fast beyond ``margin`` radii: at the wall and
    outside it). Unlike ``L_ctr`` it does not pull a camera that is inside the lumen
    towards the centerline.

    Returns:
        (N,) dimensionless.
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    c = closest if closest is not None else tree.closest(pos, segments)
    excess = np.maximum(c.distance / np.maximum(c.radius, 1e-3) - margin, 0.0)
    return np.asarray(excess ** 2)
