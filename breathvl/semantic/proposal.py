"""The semantic proposal: what the slow loop says about one frame (SPEC.md).

Names are the same everywhere (dataclass, JSON, wire): ``branch``,
``insertion_depth``, ``landmarks``, ``description``, ``confidence``, ``frame``,
``latency_ms``, ``backend``, ``rejected``, ``branch_posterior``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

POSTERIOR_FLOOR = 1e-4
"""Branches whose posterior is below this are left out of ``branch_posterior``."""


def answer_distribution(branch: str, confidence: float, names: Sequence[str]) -> NDArray[np.float64]:
    """(len(names),) what a posterior-less answer says over the branches ``names``:
    ``confidence`` on ``branch`` (which must be one of them), the rest spread evenly
    over the others. The tracker's belief and the ``atlas+openai`` backend read such
    an answer this way."""
    b = len(names)
    out = np.full(b, (1.0 - float(confidence)) / max(b - 1, 1))
    out[list(names).index(branch)] = float(confidence)
    return out


@dataclass(frozen=True)
class ProposedLandmark:
    """A branch lumen the backend sees in the frame.

    Attributes:
        name: branch name (SPEC.md names).
        x, y: pixel coordinates in the frame as sent (corner origin, distorted).
    """

    name: str
    x: float
    y: float

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "x": float(self.x), "y": float(self.y)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ProposedLandmark:
        return ProposedLandmark(str(d["name"]), float(d["x"]), float(d["y"]))


@dataclass(frozen=True)
class SemanticProposal:
    """A backend's answer for one frame.

    Attributes:
        branch: the branch the scope is in, or ``None`` when the backend could not
            answer (then ``rejected`` says why and ``confidence`` is 0).
        insertion_depth: normalized arclength ``p`` in [0, 1] along ``branch``.
        landmarks: branch lumens visible in the frame, in frame pixels.
        description: a short scene description (free text).
        confidence: in [0, 1]; for the atlas backend the posterior mass of
            ``branch``.
        frame: index of the frame the proposal was made from.
        latency_ms: wall time the backend took, ms.
        backend: the backend's name (``atlas``, ``openai``, ...).
        rejected: why the backend could not answer, else ``None``.
        branch_posterior: the backend's whole belief over branches given the frame
            alone, before any motion-context prior (branch name -> probability),
            when it has one (the atlas does; the ``openai`` backend gives only
            ``branch`` and ``confidence``: ``None``). A tracker that filters over
            time applies its own prior; ``branch`` and ``confidence`` are the
            answer with the context's prior. Branches below
            :data:`POSTERIOR_FLOOR` are left out, so the values may sum to slightly
            less than 1.
        branch_insertion_depth: for the branches of ``branch_posterior``, where
            along each the frame matches best (normalized insertion depth), when
            the backend says (the atlas); None otherwise.
    """

    branch: str | None
    insertion_depth: float
    landmarks: tuple[ProposedLandmark, ...]
    description: str
    confidence: float
    frame: int
    latency_ms: float
    backend: str
    rejected: str | None = None
    branch_posterior: dict[str, float] | None = None
    branch_insertion_depth: dict[str, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "landmarks", tuple(self.landmarks))
        object.__setattr__(self, "insertion_depth",
                           min(1.0, max(0.0, float(self.insertion_depth))))
        object.__setattr__(self, "confidence", min(1.0, max(0.0, float(self.confidence))))
        if self.branch_posterior is not None:
            object.__setattr__(self, "branch_posterior", {
                str(k): min(1.0, max(0.0, float(v))) for k, v in self.branch_posterior.items()})
        if self.rejected is not None:
            object.__setattr__(self, "branch", None)
            object.__setattr__(self, "confidence", 0.0)
            object.__setattr__(self, "branch_posterior", None)
            object.__setattr__(self, "branch_insertion_depth", None)
        if self.branch_insertion_depth is not None:
            object.__setattr__(self, "branch_insertion_depth", {
                str(k): min(1.0, max(0.0, float(v)))
                for k, v in self.branch_insertion_depth.items()})

    def insertion_depths(self) -> dict[str, float]:
        """Where along each branch the frame matches: ``branch_insertion_depth`` with
        the answer's own ``insertion_depth`` for ``branch`` when it has none (empty for
        a rejection)."""
        out = dict(self.branch_insertion_depth or {})
        if self.branch is not None:
            out.setdefault(self.branch, self.insertion_depth)
        return out

    @staticmethod
    def rejection(reason: str, frame: int, latency_ms: float, backend: str,
                  description: str = "") -> SemanticProposal:
        """The proposal of a backend that could not answer for ``reason``."""
        return SemanticProposal(branch=None, insertion_depth=0.0, landmarks=(),
                                description=description, confidence=0.0, frame=frame,
                                latency_ms=latency_ms, backend=backend, rejected=reason)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the field names above."""
        return {"branch": self.branch, "insertion_depth": float(self.insertion_depth),
                "landmarks": [lm.to_dict() for lm in self.landmarks],
                "description": self.description, "confidence": float(self.confidence),
                "frame": int(self.frame), "latency_ms": float(self.latency_ms),
                "backend": self.backend, "rejected": self.rejected,
                "branch_posterior": None if self.branch_posterior is None
                else dict(self.branch_posterior),
                "branch_insertion_depth": None if self.branch_insertion_depth is None
                else dict(self.branch_insertion_depth)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SemanticProposal:
        return SemanticProposal(
            branch=d.get("branch"), insertion_depth=float(d.get("insertion_depth", 0.0)),
            landmarks=tuple(ProposedLandmark.from_dict(lm) for lm in d.get("landmarks", ())),
            description=str(d.get("description", "")),
            confidence=float(d.get("confidence", 0.0)), frame=int(d["frame"]),
            latency_ms=float(d.get("latency_ms", 0.0)), backend=str(d.get("backend", "")),
            rejected=d.get("rejected"), branch_posterior=d.get("branch_posterior"),
            branch_insertion_depth=d.get("branch_insertion_depth"))
