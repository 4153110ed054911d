"""The airway map of one patient: surface mesh plus named centerline tree.

Mesh convention: a closed surface in CT millimetres whose *inside* is the lumen
(air); faces are wound counter-clockwise seen from outside the lumen, so normals
point out of the lumen into the wall and the mesh volume is positive. Renderers
that look from inside invert the faces themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from breathvl.airway.raycast import RayCaster
from breathvl.airway.tree import CenterlineTree
from breathvl.geometry import Intrinsics, Pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VisibleLandmark:
    """A branch landmark seen from a pose.

    Attributes:
        name: branch name.
        x, y: pixel coordinates in the frame (corner origin).
        distance: mm from the camera centre to the landmark point.
    """

    name: str
    x: float
    y: float
    distance: float


@dataclass(eq=False)
class AirwayMap:
    """A patient's airway: ``mesh`` (trimesh, mm, CT frame) and ``tree``.

    ``meta`` holds provenance (source files, generator version, seed); it is
    serialized with the map.
    """

    mesh: trimesh.Trimesh
    tree: CenterlineTree
    meta: dict[str, Any] = field(default_factory=dict)

    @cached_property
    def raycaster(self) -> RayCaster:
        """Embree BVH of the mesh, built on first use."""
        return RayCaster(self.mesh)

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        """(N,) True where (N, 3) points (mm) are inside the lumen."""
        return self.raycaster.contains(points)

    def visible_branches(self, pose: Pose, intrinsics: Intrinsics,
                         max_distance: float = 80.0,
                         exclude: set[str] | None = None) -> list[VisibleLandmark]:
        """The branches whose landmark point is visible from ``pose``.

        A landmark is visible when it lies in front of the camera, projects inside
        the image, is at most ``max_distance`` mm away, and the line of sight to it
        crosses no airway wall. Branches without a landmark, and those in
        ``exclude``, are skipped. Sorted by distance, nearest first.
        """
        names = [b.name for b in self.tree
                 if b.landmark is not None and not (exclude and b.name in exclude)]
        if not names:
            return []
        pts = np.stack([self.tree[n].landmark for n in names])  # type: ignore[misc]
        cam = pose.world_to_camera(pts)
        uv, front = intrinsics.project(cam)
        dist = np.linalg.norm(pts - pose.position, axis=1)
        ok = front & intrinsics.in_image(uv) & (dist <= max_distance)
        if ok.any():
            sel = np.flatnonzero(ok)
            ok[sel] = self.raycaster.visible(pose.position, pts[sel])
        out = [VisibleLandmark(names[i], float(uv[i, 0]), float(uv[i, 1]), float(dist[i]))
               for i in np.flatnonzero(ok)]
        return sorted(out, key=lambda v: v.distance)
