"""What happened to one frame: its status, typed, and its text form.

The text form is what ``frames.jsonl`` (``FrameEstimate.status``) and the wire
(``PoseUpdate.status``) carry, unchanged: ``ok`` (registered), ``semantic-only``
(the estimate is the semantic pose) or ``held:<reason>`` (not registered, the pose
held: ``held:no-structure``, ``held:perception-unavailable``,
``held:registration-unavailable``; the client's ``held:frame-dropped``,
``held:bad-frame``). Code tests a status through :class:`FrameStatus`, never by
matching its text; :meth:`FrameStatus.parse` is the one reader of the text form.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class FrameState(StrEnum):
    """The kind of a frame's status (its text form before any ``:reason``)."""

    OK = "ok"
    HELD = "held"
    SEMANTIC_ONLY = "semantic-only"


@dataclass(frozen=True)
class FrameStatus:
    """A frame's status.

    Attributes:
        state: registered, held or semantic-only.
        reason: why a held frame was held (``no-structure``, ``<stage>-unavailable``,
            ``frame-dropped``, ...); empty otherwise.
    """

    state: FrameState
    reason: str = ""

    @classmethod
    def held_because(cls, reason: str) -> FrameStatus:
        """A held frame, ``held:<reason>``."""
        return cls(FrameState.HELD, reason)

    @classmethod
    def stage_unavailable(cls, stage: str) -> FrameStatus:
        """A frame held because the ``stage`` service did not answer
        (``held:<stage>-unavailable``)."""
        return cls.held_because(f"{stage}-unavailable")

    @classmethod
    def frame_error(cls, code: str) -> FrameStatus:
        """A frame held for a gateway ``FrameError`` code:
        ``FRAME_DROPPED`` -> ``held:frame-dropped``."""
        return cls.held_because(code.lower().replace("_", "-"))

    @classmethod
    def parse(cls, text: str) -> FrameStatus:
        """The status whose text form is ``text``; ValueError for an unknown one."""
        head, sep, reason = text.partition(":")
        try:
            state = FrameState(head)
        except ValueError:
            raise ValueError(f"unknown frame status {text!r}") from None
        if sep and state is not FrameState.HELD:
            raise ValueError(f"unknown frame status {text!r}")
        return cls(state, reason)

    @property
    def held(self) -> bool:
        """The frame was not registered; its pose is the previous one."""
        return self.state is FrameState.HELD

    def __str__(self) -> str:
        if self.state is FrameState.HELD:
            return f"{self.state.value}:{self.reason}"
        return self.state.value


OK = FrameStatus(FrameState.OK)
SEMANTIC_ONLY = FrameStatus(FrameState.SEMANTIC_ONLY)
NO_STRUCTURE = FrameStatus.held_because("no-structure")


def is_held(text: str | None) -> bool:
    """Whether the text form of a status (as read from ``frames.jsonl`` or the wire;
    None or an unknown status: False) is a held frame."""
    if text is None:
        return False
    try:
        return FrameStatus.parse(text).held
    except ValueError:
        return False
