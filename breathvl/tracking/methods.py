"""The tracking methods compared in the paper, as named options.

| name | cost | initial pose of a frame |
|---|---|---|
| ``depth-reg`` | depth term only | previous frame's estimate |
| ``fam`` | full FAM cost | previous frame's estimate |
| ``breath-vl`` | full FAM cost | semantic pose when a fresh proposal passes the consistency check, else previous |
| ``breath-vl-depth`` | depth term only | as ``breath-vl`` |
| ``semantic-only`` | none (no registration) | the semantic pose of the latest valid proposal |
"""

from __future__ import annotations

from dataclasses import dataclass

from breathvl.errors import BreathVLError
from breathvl.registration.cost import CostWeights


@dataclass(frozen=True)
class Method:
    """What a tracking method does on each frame."""

    name: str
    weights: CostWeights | None  # None = no registration
    semantic: bool

    @property
    def registers(self) -> bool:
        return self.weights is not None


METHODS: dict[str, Method] = {
    "depth-reg": Method("depth-reg", CostWeights.depth_only(), semantic=False),
    "fam": Method("fam", CostWeights(), semantic=False),
    "breath-vl": Method("breath-vl", CostWeights(), semantic=True),
    "breath-vl-depth": Method("breath-vl-depth", CostWeights.depth_only(), semantic=True),
    "semantic-only": Method("semantic-only", None, semantic=True),
}


def get_method(name: str) -> Method:
    """The method called ``name``; BreathVLError listing the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise BreathVLError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None
