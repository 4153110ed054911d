"""Where a session starts when the navigation UI knows better than the tracker.

By default the tracker finds the scope from the frames, starting from a belief
spread over the root branch (the trachea). A UI may instead pass a
:class:`StartHint`: a branch and an insertion depth, or a full camera pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from breathvl.airway.tree import CenterlineTree
from breathvl.errors import UnknownBranch
from breathvl.geometry import Pose


@dataclass(frozen=True)
class StartHint:
    """A known start: either ``branch`` with ``insertion_depth`` (normalized
    arclength in [0, 1] along it) or ``pose`` (camera-to-CT, mm), not both.

    Raises:
        ValueError: neither or both given, or a depth outside [0, 1].
    """

    branch: str | None = None
    insertion_depth: float = 0.0
    pose: Pose | None = None

    def __post_init__(self) -> None:
        if (self.branch is None) == (self.pose is None):
            raise ValueError("a start hint is a branch with an insertion depth, or a pose "
                             "(exactly one of them)")
        if not 0.0 <= float(self.insertion_depth) <= 1.0:
            raise ValueError(f"start insertion depth must be in [0, 1], "
                             f"got {self.insertion_depth}")

    def check(self, tree: CenterlineTree) -> None:
        """UnknownBranch when the hint names a branch the map does not have."""
        if self.branch is not None and self.branch not in tree:
            raise UnknownBranch(f"start branch {self.branch!r} is not in the map")

    def start_pose(self, tree: CenterlineTree, up_hint: Pose | None = None) -> Pose:
        """The camera pose the hint stands for: ``pose`` itself, or the centerline
        point at ``insertion_depth`` along ``branch`` looking distally, image-up as
        ``up_hint``'s (default: the patient's anterior, as
        :func:`breathvl.tracking.tracker.initial_pose`)."""
        if self.pose is not None:
            return self.pose
        self.check(tree)
        assert self.branch is not None
        pos = tree.point_at_depth(self.branch, self.insertion_depth)
        fwd = tree.tangent_at_depth(self.branch, self.insertion_depth)
        if up_hint is not None:
            up = -up_hint.rotation[:, 1]
        else:
            up = np.array([0.0, -1.0, 0.0]) if tree.orientation == "LPS" else np.array(
                [0.0, 1.0, 0.0])
        return Pose.look_at(pos, fwd, up)
