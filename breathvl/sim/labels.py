"""Per-frame labels, computed the way the paper labels its data.

* ``branch``: the branch whose centerline is nearest the camera centre.
* ``insertion_depth``: normalized arclength of the closest point on that branch.
* ``landmarks``: the branches (other than the current one and its ancestors) whose
  landmark point is visible from the pose (in front, inside the image, no wall in
  the way, at most ``max_distance`` mm away, and with a lumen that would look at
  least ``min_lumen_px`` pixels wide), with their pixel coordinates. With a scope
  look's field-of-view mask (:func:`breathvl.sim.scope_variation.fov_mask`), a
  landmark whose pixel is black (outside the mask) is not labelled.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import FrameLabel, LandmarkModel


def label_frame(amap: AirwayMap, pose: Pose, intrinsics: Intrinsics, t: float, frame: int,
                has_gt: bool, degradations: list[str], max_distance: float = 60.0,
                min_lumen_px: float = 3.0, fov: NDArray[np.bool_] | None = None
                ) -> FrameLabel:
    """The ground-truth label of one frame (branch and landmarks null/empty without GT).

    ``fov``: (H, W) bool, True where the scope sees; None = the whole image.
    """
    if not has_gt:
        return FrameLabel(t=t, frame=frame, has_gt=False, branch=None, insertion_depth=None,
                          landmarks=[], degradations=degradations)
    names, depth = amap.tree.locate(pose.position[None, :])
    branch = names[0]
    exclude = {branch, *amap.tree.ancestors(branch)}
    visible = amap.visible_branches(pose, intrinsics, max_distance=max_distance, exclude=exclude)
    lmks = []
    for v in visible:
        lumen_px = 2.0 * amap.tree[v.name].radii.min() * intrinsics.fx / max(v.distance, 1e-6)
        if lumen_px >= min_lumen_px and (fov is None or inside_fov(fov, v.x, v.y)):
            lmks.append(LandmarkModel(name=v.name, x=round(v.x, 3), y=round(v.y, 3)))
    return FrameLabel(t=t, frame=frame, has_gt=True, branch=branch,
                      insertion_depth=float(depth[0]), landmarks=lmks,
                      degradations=degradations)


def inside_fov(fov: NDArray[np.bool_], x: float, y: float) -> bool:
    """Whether the pixel holding the point (x, y) (px, corner origin) is inside ``fov``."""
    h, w = fov.shape
    col, row = int(np.floor(x)), int(np.floor(y))
    return 0 <= row < h and 0 <= col < w and bool(fov[row, col])
