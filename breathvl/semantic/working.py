"""The slow loop at the working resolution (:mod:`breathvl.perception.working`): a
backend built for the working camera is sent the reduced frame, and the landmarks
it proposes are returned in frame pixels."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from breathvl.perception.working import reduce_frame
from breathvl.semantic.backend import SemanticBackend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal


def proposal_to_frame(proposal: SemanticProposal, factor: int) -> SemanticProposal:
    """A proposal made from a frame reduced by ``factor``, its landmarks in frame pixels."""
    if factor == 1 or not proposal.landmarks:
        return proposal
    return replace(proposal, landmarks=tuple(replace(m, x=m.x * factor, y=m.y * factor)
                                             for m in proposal.landmarks))


class WorkingBackend:
    """``inner`` (built for the working camera) proposing from frames reduced by
    ``factor``; landmarks in frame pixels. ``factor`` 1 is ``inner`` itself."""

    def __init__(self, inner: SemanticBackend, factor: int) -> None:
        if factor < 1:
            raise ValueError(f"working factor must be >= 1, got {factor}")
        self.inner = inner
        self.factor = int(factor)
        self.name = inner.name

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        if self.factor == 1:
            return self.inner.propose(frame, frame_index, context)
        return proposal_to_frame(
            self.inner.propose(reduce_frame(frame, self.factor), frame_index, context),
            self.factor)
