"""Domain exceptions of the library.

Each boundary (CLI, REST, gRPC) maps these once, in one place. Messages are meant
for a user: they name the problem and, where there is one, the fix.
"""

from __future__ import annotations

from typing import Any


class BreathVLError(Exception):
    """Base class of every error the library raises on purpose."""


class InvalidAirwayMap(BreathVLError):
    """An airway mesh or centerline tree that cannot be used as it is.

    Attributes:
        problems: one human-readable line per problem found.
        repaired: where a repair is possible, the repaired ``trimesh.Trimesh``
            (offered, never applied silently); otherwise ``None``.
    """

    def __init__(self, problems: list[str] | str, repaired: Any | None = None) -> None:
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        self.repaired = repaired
        super().__init__("; ".join(self.problems))


class UnknownBranch(BreathVLError, KeyError):
    """A branch name that the patient's centerline tree does not have."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "unknown branch"


class InvalidCase(BreathVLError):
    """A case or result folder that is missing files or holds inconsistent data."""


class BadFrame(BreathVLError):
    """A video frame that cannot be used (corrupt, wrong size, wrong type)."""


class RenderingUnavailable(BreathVLError):
    """No offscreen OpenGL platform (EGL or OSMesa) could be started."""


class StageUnavailable(BreathVLError):
    """A tracking stage that runs elsewhere (a perception or registration service)
    did not answer in time. The tracker holds the pose for that frame and says so in
    its status (``held:<stage>-unavailable``) instead of stopping.

    Attributes:
        stage: ``perception`` or ``registration``.
    """

    def __init__(self, stage: str, message: str) -> None:
        self.stage = stage
        super().__init__(f"{stage} unavailable: {message}")


class UnknownBackend(BreathVLError):
    """A semantic backend name that no factory is registered for."""


class BackendUnavailable(BreathVLError):
    """A known semantic backend that cannot be used here (a server, model or setting
    it needs is missing or wrong)."""


class InvalidPrompt(BackendUnavailable):
    """A prompt file of the ``openai`` semantic backend that cannot be used (missing,
    not JSON, wrong fields)."""


class InvalidCheckpoint(BreathVLError, ValueError):
    """A tracker checkpoint that does not fit this tracker (another map, method or
    format version), or is malformed."""
