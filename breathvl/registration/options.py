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
    """

    optimizer: str = "powell"
    max_evaluations: int = 60
    render_width: int = 24
    reorient_rolls: int = 12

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
