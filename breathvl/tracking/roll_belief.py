"""Roll kept as a distribution until a bifurcation's layout settles it.

Inside a round tube the depth map does not show the scope's roll: every roll about
the optical axis costs the same, and a tracker that picks one picks it by chance.
:class:`RollBelief` keeps, for the reported pose, a probability over ``bins``
rolls about its optical axis (bin 0: the pose's own roll, bin k: rolled by
``2πk / bins``). Each frame the registration cost of the pose rolled to every bin
is evidence, ``floor + (1 - floor) · exp(-(c_k - min c) / temperature)`` (a floor,
because one frame's cost can be wrong: a blurred frame, a pose not yet refined, so
that only several frames that agree move the belief); the belief forgets a little
(``forget``: mixed with uniform) so that old evidence can be overturned. The roll is
*resolved* while bin 0 holds at least ``resolved_above`` of the mass; when another
bin holds ``switch_above``, the tracker rolls its pose there
(:meth:`RollBelief.switch`) and the belief turns with it.

The bins are relative to the reported pose: a roll that the pose makes with the
scope (read from the frames, or refined) carries the belief along, so the roll's
continuity comes from the frame motion and its absolute value from the evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.geometry import Pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RollSettings:
    """Parameters of the roll belief (see the module docstring).

    Attributes:
        bins: rolls kept, evenly spaced over a turn.
        temperature: cost difference that divides a bin's likelihood by e.
        floor: the lowest likelihood one frame gives a bin.
        forget: fraction of uniform mixed in per frame.
        resolved_above: bin 0's mass above which the roll is resolved.
        switch_above: another bin's mass above which the pose is rolled there.
    """

    bins: int = 8
    temperature: float = 0.02
    floor: float = 0.5
    forget: float = 0.03
    resolved_above: float = 0.7
    switch_above: float = 0.85


class RollBelief:
    """The roll distribution of one session (starts uniform: unresolved)."""

    def __init__(self, settings: RollSettings | None = None) -> None:
        self.settings = s = settings or RollSettings()
        if s.bins < 2:
            raise ValueError(f"a roll belief needs at least 2 bins, got {s.bins}")
        self.probability: FloatArray = np.full(s.bins, 1.0 / s.bins)
        # the rotations about the optical axis to bins 1, 2, ..., built once
        self._turns = [Rotation.from_rotvec([0.0, 0.0, a]).as_matrix() for a in self.angles[1:]]

    @property
    def angles(self) -> FloatArray:
        """(bins,) the bins' rolls from the reported pose, rad (bin 0 is 0)."""
        return np.arange(self.settings.bins, dtype=np.float64) * (2 * np.pi / self.settings.bins)

    def rolled(self, pose: Pose) -> list[Pose]:
        """``pose`` rolled about its optical axis to every bin but 0."""
        return [Pose(pose.rotation @ turn, pose.position) for turn in self._turns]

    def observe(self, costs: FloatArray) -> None:
        """Evidence from the costs (bins,) of the pose rolled to every bin (bin 0:
        the pose itself); non-finite costs are no evidence."""
        s = self.settings
        c = np.asarray(costs, dtype=np.float64).reshape(-1)
        if c.shape != (s.bins,):
            raise ValueError(f"{c.size} roll costs for {s.bins} bins")
        p = (1.0 - s.forget) * self.probability + s.forget / s.bins
        if np.all(np.isfinite(c)):
            p = p * (s.floor + (1.0 - s.floor) * np.exp(-(c - c.min())
                                                       / max(s.temperature, 1e-12)))
        self.probability = p / p.sum()

    def forget_all(self) -> None:
        """Back to uniform (the track was lost: its roll means nothing)."""
        self.probability = np.full(self.settings.bins, 1.0 / self.settings.bins)

    @property
    def resolved(self) -> bool:
        """Bin 0 (the reported roll) holds at least ``resolved_above``."""
        return bool(self.probability[0] >= self.settings.resolved_above)

    def switch(self) -> float | None:
        """The roll (rad) to turn the pose by when another bin holds
        ``switch_above`` of the mass, turning the belief with it; else None."""
        k = int(np.argmax(self.probability))
        if k == 0 or self.probability[k] < self.settings.switch_above:
            return None
        self.probability = np.roll(self.probability, -k)
        return float(self.angles[k])

    def state(self) -> list[float]:
        """The probabilities, JSON-ready (:meth:`restore` takes them back)."""
        return [float(v) for v in self.probability]

    def restore(self, state: list[float]) -> None:
        """Take back :meth:`state`; ValueError when it does not fit."""
        p = np.asarray(state, dtype=np.float64)
        if p.shape != (self.settings.bins,) or not np.all(np.isfinite(p)) or \
                np.any(p < 0) or p.sum() <= 0:
            raise ValueError(f"a roll belief of {self.settings.bins} bins, got {state!r}")
        self.probability = p / p.sum()
