"""Roll from the lumens: the layout of the child lumens the frame shows, against
where the map's child branches project (the BronchoTrack idea).

In a round lumen the depth barely shows the scope's roll; at a bifurcation the
child openings do. For a pose, the branches ahead project to image points; the
detected lumens are image points too. Rolling the camera about its optical axis
turns the projections about the principal point, so the roll that best lines up
the lumens' directions from the principal point with the projected branches'
directions (one-to-one, the nearest angles) is the roll correction. Which child
the scope enters then follows from the corrected pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap, VisibleLandmark
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.lumens import Lumen

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RollFit:
    """The roll that lines the lumens up with the projected branches.

    Attributes:
        roll: correction about the optical axis, rad (apply as ``R · Rz(roll)``).
        residual: mean angular distance (rad) of the matched pairs after it.
        matched: number of lumen-branch pairs.
    """

    roll: float
    residual: float
    matched: int

    def apply(self, pose: Pose) -> Pose:
        """``pose`` rolled by the correction."""
        return Pose(pose.rotation @ Rotation.from_rotvec([0.0, 0.0, self.roll]).as_matrix(),
                    pose.position)


def _angles(points: FloatArray, intrinsics: Intrinsics, min_radius: float) -> FloatArray:
    d = points - np.array([intrinsics.cx, intrinsics.cy])[None, :]
    keep = np.linalg.norm(d, axis=1) >= min_radius
    return np.asarray(np.arctan2(d[keep, 1], d[keep, 0]))


def fit_roll(lumens: Sequence[Lumen], branches: Sequence[VisibleLandmark],
             intrinsics: Intrinsics, steps: int = 72,
             min_radius_fraction: float = 0.06) -> RollFit | None:
    """The roll correction of a pose from the frame's lumens and the branches
    visible from the pose (frame pixels, corner origin, both).

    Only the lumens with no child lumen (the openings themselves) and points at
    least ``min_radius_fraction · min(W, H)`` from the principal point take part
    (a lumen straight ahead has no direction). Needs at least two of each; None
    otherwise. The roll is searched on ``steps`` angles over the full turn, the
    pairs matched one-to-one by the Hungarian method at each.
    """
    parents = {lm.parent_id for lm in lumens if lm.parent_id is not None}
    leaves = [lm for lm in lumens if lm.track_id not in parents]
    r_min = min_radius_fraction * min(intrinsics.width, intrinsics.height)
    a = _angles(np.array([[lm.x, lm.y] for lm in leaves]).reshape(-1, 2), intrinsics, r_min)
    b = _angles(np.array([[v.x, v.y] for v in branches]).reshape(-1, 2), intrinsics, r_min)
    if len(a) < 2 or len(b) < 2:
        return None
    best: RollFit | None = None
    for roll in np.arange(steps) * (2 * np.pi / steps):
        # a camera rolled by +roll sees the scene turned by -roll in the image
        diff = np.angle(np.exp(1j * (a[:, None] - (b[None, :] - roll))))
        cost = np.abs(diff)
        rows, cols = linear_sum_assignment(cost)
        residual = float(cost[rows, cols].mean())
        if best is None or residual < best.residual:
            best = RollFit(float(np.angle(np.exp(1j * roll))), residual, len(rows))
    return best


def roll_from_lumens(amap: AirwayMap, intrinsics: Intrinsics, pose: Pose,
                     lumens: Sequence[Lumen], max_residual: float,
                     min_roll: float) -> Pose | None:
    """``pose`` rolled as the lumens say (:func:`fit_roll` against the visible
    children of the pose's branch), a candidate for the next frame; None when the
    lumens do not say (a fit whose residual is above ``max_residual`` rad), or agree
    already (a roll below ``min_roll`` rad)."""
    tree = amap.tree
    names, _ = tree.locate(pose.position[None, :])
    children = set(tree.children(names[0]))
    if len(children) < 2:
        return None
    exclude = {b.name for b in tree} - children
    ahead = amap.visible_branches(pose, intrinsics, exclude=exclude)
    fit = fit_roll(lumens, ahead, intrinsics)
    if fit is None or fit.residual > max_residual or abs(fit.roll) < min_roll:
        return None
    return fit.apply(pose)
