"""The registration budget: the one place where its defaults are written.

The command line, the tracker (:func:`breathvl.tracking.tracker.local_tracker`),
the gateway's session options, its remote registrar and the registration service
all take a :class:`RegistrationOptions` (or fall back to its defaults), so a
default changed here changes everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

OPTIMIZER_NAMES = ("powell", "batched")
"""The optimizers :func:`breathvl.registration.optimizer.make_optimizer` knows, in
the order error messages list them."""

DEPTH_SAMPLINGS = ("area", "center")
"""How a depth map is resampled to the registration grid
(:func:`breathvl.registration.fam.depth_grid`), in the order error messages list them."""


def check_depth_sampling(name: str) -> str:
    """``name`` when it is one of :data:`DEPTH_SAMPLINGS`, else ValueError naming them."""
    if name not in DEPTH_SAMPLINGS:
        raise ValueError(f"unknown depth sampling {name!r}; known: {', '.join(DEPTH_SAMPLINGS)}")
    return name


@dataclass(frozen=True)
class RegistrationOptions:
    """How one frame is registered.

    Attributes:
        optimizer: ``powell`` (scipy Powell, as in the paper) or ``batched``
            (:data:`OPTIMIZER_NAMES`).
        max_evaluations: cost evaluations per frame (the optimizer's budget; the
            reorientation's poses are not counted in it).
        render_width: width of the registration depth grid, px.
        reorient_rolls: on frames that start from a semantic pose (and the first
            frame), the start's rotation is chosen among this many rolls of two view
            directions by the cost (0 = the tracker never reorients; a registrar
            asked to reorient tries at least one roll,
            :meth:`registrar_rolls`).
        depth_sampling: how the frame's depth map is resampled to the grid
            (:data:`DEPTH_SAMPLINGS`): ``area``, the mean over each cell (the
            paper's methods), or ``center``, bilinear at each cell's centre, where
            the renderer casts that cell's ray (the navigator's).
    """

    optimizer: str = "powell"
    max_evaluations: int = 60
    render_width: int = 24
    reorient_rolls: int = 12
    depth_sampling: str = "area"

    def __post_init__(self) -> None:
        check_depth_sampling(self.depth_sampling)

    @property
    def reorients(self) -> bool:
        """Whether the tracker asks the registrar to reorient at all."""
        return self.reorient_rolls > 0

    @property
    def registrar_rolls(self) -> int:
        """The rolls per view direction a registrar tries when asked to reorient
        (at least 1: with ``reorient_rolls`` 0 it is never asked)."""
        return max(1, self.reorient_rolls)


DEFAULT_REGISTRATION = RegistrationOptions()
