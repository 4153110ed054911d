"""The ``atlas+openai`` backend: a VLM's answer and the atlas's posterior, together.

The atlas reads the frame against renderings of the patient's map and gives a
posterior over the branches; a VLM behind an OpenAI-compatible server (the ``openai``
backend) gives one answered branch, a confidence and a description. This backend asks
both for the same frame, at the same time, and answers with their product:

    posterior(b) ∝ atlas(b) · L(b) ** vlm_weight,
    L(b) = confidence if b is the VLM's branch, else (1 - confidence) / (B - 1)

over the tree's B branches (an atlas branch below
:data:`~breathvl.semantic.proposal.POSTERIOR_FLOOR` counts as the floor). The branch
is the product's most likely one; its insertion depth, the other branches' depths and
the landmarks are the atlas's (it has the map's geometry); the description is the
VLM's. ``vlm_weight`` < 1 tempers the VLM: its errors are not spread evenly over the
other branches as ``L`` assumes, and its motion context is the tracker's own.

When one of the two cannot answer (a rejection, a server that is down), the other's
proposal is the answer, named as this backend's, with the reason in its description;
when neither can, the proposal is rejected with the VLM's reason.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BackendUnavailable
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import POSTERIOR_FLOOR, SemanticProposal, answer_distribution


class _Proposer(Protocol):
    """What this backend asks: a :class:`~breathvl.semantic.backend.SemanticBackend`
    (named here by its method, so that the registry can import this module)."""

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal: ...


NAME = "atlas+openai"
DEFAULT_VLM_WEIGHT = 0.1
"""Chosen on the tracking bench's tuning seeds 101–104 with the shipped VLM and the
navigator, among 0.1, 0.25 and 0.5 (docs/openai-backend.md)."""


def fuse(atlas: SemanticProposal, vlm: SemanticProposal, names: tuple[str, ...],
         vlm_weight: float) -> SemanticProposal:
    """The product of ``atlas``'s posterior and ``vlm``'s answer over the branches
    ``names`` (module docstring); both must be answers (not rejected), ``atlas`` with a
    posterior."""
    post = atlas.branch_posterior or {}
    prior = np.array([max(float(post.get(n, 0.0)), POSTERIOR_FLOOR) for n in names])
    conf = min(max(float(vlm.confidence), 1e-6), 1.0 - 1e-6)
    lik = (answer_distribution(vlm.branch, conf, names) if vlm.branch in names
           else np.full(len(names), (1.0 - conf) / max(len(names) - 1, 1)))
    fused = prior * lik ** float(vlm_weight)
    fused /= fused.sum()
    best = int(np.argmax(fused))
    branch = names[best]
    depths = atlas.insertion_depths()
    depth = depths.get(branch, vlm.insertion_depth if branch == vlm.branch else 0.5)
    kept = {n: float(p) for n, p in zip(names, fused, strict=True) if p >= POSTERIOR_FLOOR}
    return SemanticProposal(
        branch=branch, insertion_depth=depth, landmarks=atlas.landmarks,
        description=vlm.description, confidence=float(fused[best]), frame=atlas.frame,
        latency_ms=max(atlas.latency_ms, vlm.latency_ms), backend=NAME,
        branch_posterior=kept,
        branch_insertion_depth={n: d for n, d in depths.items() if n in kept})


def _as_fused(p: SemanticProposal, note: str, latency_ms: float) -> SemanticProposal:
    text = f"{p.description} [{note}]" if p.description else f"[{note}]"
    return replace(p, description=text, latency_ms=latency_ms, backend=NAME)


class FusedBackend:
    """The atlas and a VLM asked together (module docstring).

    Args:
        atlas: the patient's atlas backend (gives ``branch_posterior``).
        vlm: the ``openai`` backend.
        names: the tree's branch names.
        vlm_weight: the exponent on the VLM's likelihood, in [0, 1].
    Raises:
        BackendUnavailable: a weight outside [0, 1].
    """

    name = NAME

    def __init__(self, atlas: _Proposer, vlm: _Proposer, names: tuple[str, ...],
                 vlm_weight: float = DEFAULT_VLM_WEIGHT) -> None:
        if not 0.0 <= float(vlm_weight) <= 1.0:
            raise BackendUnavailable(f"vlm_weight must be in [0, 1], got {vlm_weight}")
        self.atlas, self.vlm, self.names = atlas, vlm, tuple(names)
        self.vlm_weight = float(vlm_weight)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fused-vlm")

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        """See :class:`breathvl.semantic.backend.SemanticBackend`: the VLM is asked in a
        thread of its own while the atlas answers here. Raises BadFrame."""
        t0 = time.perf_counter()
        asked = self._pool.submit(self.vlm.propose, frame, frame_index, context)
        try:
            atlas = self.atlas.propose(frame, frame_index, context)
        finally:
            vlm = asked.result()
        ms = (time.perf_counter() - t0) * 1000.0
        atlas_ok = atlas.rejected is None and bool(atlas.branch_posterior)
        vlm_ok = vlm.rejected is None and vlm.branch is not None
        if atlas_ok and vlm_ok:
            return replace(fuse(atlas, vlm, self.names, self.vlm_weight), latency_ms=ms)
        if atlas_ok:
            return _as_fused(atlas, f"atlas only: vlm {vlm.rejected or 'gave no branch'}", ms)
        if vlm_ok:
            return _as_fused(vlm, f"vlm only: atlas {atlas.rejected or 'gave no posterior'}",
                             ms)
        return SemanticProposal.rejection(vlm.rejected or atlas.rejected or "no_answer",
                                          frame_index, ms, NAME,
                                          f"atlas: {atlas.rejected}; vlm: {vlm.rejected}")

    def close(self) -> None:
        """Stop the VLM's thread."""
        self._pool.shutdown(wait=False)
