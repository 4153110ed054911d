"""A prior the refinement minimizes together with the registration cost.

The compass search (:func:`~breathvl.registration.optimizer.refine_many`) moves a
pose to where the frame's cost is lowest. Where that cost is flat (a round tube
says nothing of the roll, a long straight trachea little of how far down the scope
is), the search drifts along the flat direction by whatever the depth estimate's
errors favour, frame after frame. A :class:`RefinePrior` is what the caller
already believes about the pose, added to the cost the search compares (never to
the costs it reports): a squared angle to each of some reference rotations, and a
squared distance to a reference position.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import rotation_angles

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RotationPrior:
    """``weight`` per rad² of rotation away from ``rotation`` ((3, 3),
    camera-to-CT)."""

    rotation: FloatArray
    weight: float


@dataclass(frozen=True)
class RefinePrior:
    """The refinement's prior: ``Σ wᵢ · angle(Rᵢ, R)²`` (rad) over ``rotations``,
    plus ``position_weight · |p − position|²`` (mm²) when ``position`` is given.

    Raises ValueError for a rotation that is not (3, 3), a position that is not
    (3,), a weight that is negative or not finite, or a position weight without a
    position."""

    rotations: tuple[RotationPrior, ...] = ()
    position: FloatArray | None = None
    position_weight: float = 0.0

    def __post_init__(self) -> None:
        for r in self.rotations:
            if np.shape(r.rotation) != (3, 3) or not np.all(np.isfinite(r.rotation)):
                raise ValueError("a rotation prior's rotation must be a finite 3x3 matrix")
            if not (np.isfinite(r.weight) and r.weight >= 0):
                raise ValueError(f"a rotation prior's weight must be >= 0, not {r.weight}")
        if not (np.isfinite(self.position_weight) and self.position_weight >= 0):
            raise ValueError(f"the position weight must be >= 0, not {self.position_weight}")
        if self.position is None:
            if self.position_weight > 0:
                raise ValueError("a position weight needs a position")
        elif np.shape(self.position) != (3,) or not np.all(np.isfinite(self.position)):
            raise ValueError("the prior's position must be 3 finite values (mm)")

    @staticmethod
    def of(rotations: Sequence[tuple[FloatArray | None, float]],
           position: FloatArray | None = None, position_weight: float = 0.0) -> RefinePrior:
        """A prior from (rotation, weight) pairs, leaving out those without a rotation
        or of weight 0, and the position weight when there is no position."""
        kept = tuple(RotationPrior(np.asarray(r, dtype=np.float64), float(w))
                     for r, w in rotations if r is not None and w > 0)
        pos = None if position is None else np.asarray(position, dtype=np.float64)
        return RefinePrior(kept, pos, float(position_weight) if pos is not None else 0.0)

    def cost(self, rotations: FloatArray, positions: FloatArray) -> FloatArray:
        """(N,) prior of N poses: ``rotations`` (N, 3, 3), ``positions`` (N, 3) mm."""
        rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        out = np.zeros(len(rot))
        for r in self.rotations:
            out += r.weight * rotation_angles(r.rotation, rot) ** 2
        if self.position is not None and self.position_weight > 0:
            d = np.asarray(positions, dtype=np.float64).reshape(-1, 3) - self.position
            out += self.position_weight * np.einsum("ij,ij->i", d, d)
        return out
