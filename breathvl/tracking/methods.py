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

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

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

    @property
    def self_context(self) -> bool:
        """The semantic loop's motion context is made of the backend's own answers
        (the method does not register them: ``semantic-only``)."""
        return not self.registers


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


def semantic_backend_options(backend: str, self_context: bool,
                             options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The constructor options of the semantic backend ``backend`` for a session:
    ``options`` as given; when the motion context is the backend's own answers
    (``self_context``, :attr:`Method.self_context`) and the backend is the ``atlas``
    with no options given, ``AtlasSettings.for_self_context()`` (its milder prior).
    The one place of this rule: ``breathvl track`` and the vlm service use it."""
    out = dict(options or {})
    if self_context and backend == "atlas" and not out:
        from breathvl.semantic.atlas import AtlasSettings

        out["settings"] = AtlasSettings.for_self_context()
    return out
