"""The motion context of the semantic loop: the last few distinct branches visited.

The context is built from the branches of the poses the system itself *estimated*
(never from ground truth at run time, SPEC.md), so that a backend can be prompted
with where the scope has just been ("The scope has passed Trachea → RMB → RIB").

Hysteresis: at a bifurcation the estimated branch can flicker between parent and
child for a few frames. :class:`MotionHistory` therefore lets a branch enter the
history only once it has been the estimate for ``min_frames`` consecutive frames
(default 2). A frame without an estimate (``None``) breaks the streak and leaves the
history unchanged.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

CONTEXT_SIZE = 3
"""The paper's motion context: the last three distinct branches."""


@dataclass(frozen=True)
class MotionContext:
    """The last distinct branches visited, oldest first.

    Attributes:
        branches: up to ``size`` branch names (SPEC.md names), oldest first;
            consecutive repeats are collapsed, so no two neighbours are equal
            (A → B → A is three entries).
    """

    branches: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "branches", tuple(str(b) for b in self.branches))

    @property
    def current(self) -> str | None:
        """The most recent branch, or ``None`` for an empty context."""
        return self.branches[-1] if self.branches else None

    @property
    def empty(self) -> bool:
        return not self.branches

    def text(self) -> str:
        """The context as the sentence a vision-language model is prompted with."""
        if not self.branches:
            return "The scope's recent path through the airway is unknown."
        return "The scope has passed " + " → ".join(self.branches)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{"branches": [...]}``."""
        return {"branches": list(self.branches)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> MotionContext:
        return MotionContext(tuple(d.get("branches", ())))


class MotionHistory:
    """Builds the :class:`MotionContext` from the branch of every estimated pose.

    Args:
        size: how many distinct branches the context keeps (the paper: 3).
        min_frames: a branch enters the history only after it has been the
            estimate for this many consecutive frames (1 = at once; default 2
            keeps one-frame flicker at bifurcations out).
    """

    def __init__(self, size: int = CONTEXT_SIZE, min_frames: int = 2) -> None:
        if size < 1:
            raise ValueError(f"motion history size must be at least 1, got {size}")
        if min_frames < 1:
            raise ValueError(f"min_frames must be at least 1, got {min_frames}")
        self.size = size
        self.min_frames = min_frames
        self._branches: deque[str] = deque(maxlen=size)
        self._candidate: str | None = None
        self._streak = 0

    def update(self, branch: str | None) -> MotionContext:
        """Feed the branch of this frame's estimated pose (``None``: no estimate);
        returns the context after the frame."""
        if branch is None:
            self._candidate, self._streak = None, 0
            return self.context()
        if branch == self._candidate:
            self._streak += 1
        else:
            self._candidate, self._streak = branch, 1
        if self._streak >= self.min_frames and (
                not self._branches or self._branches[-1] != branch):
            self._branches.append(branch)
        return self.context()

    def context(self) -> MotionContext:
        """The current context (oldest first)."""
        return MotionContext(tuple(self._branches))

    def reset(self) -> None:
        """Forget everything (a new session, or the tracker declared itself lost)."""
        self._branches.clear()
        self._candidate, self._streak = None, 0

    def state(self) -> dict[str, Any]:
        """JSON-ready state (:meth:`restore` takes it back): the branches kept, the
        candidate branch and its streak of frames."""
        return {"branches": list(self._branches), "candidate": self._candidate,
                "streak": self._streak}

    def restore(self, state: dict[str, Any]) -> None:
        """Take back what :meth:`state` returned (KeyError/TypeError when malformed)."""
        branches = [str(b) for b in state["branches"]]
        self._branches = deque(branches[-self.size:], maxlen=self.size)
        candidate = state["candidate"]
        self._candidate = None if candidate is None else str(candidate)
        self._streak = int(state["streak"])
