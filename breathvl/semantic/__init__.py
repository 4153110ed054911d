"""The semantic loop (SPEC.md): motion context, semantic proposals, the consistency
check, and the backends that make proposals.

The embedded backend (``atlas``, :mod:`breathvl.semantic.atlas`) and the ``openai``
one (:mod:`breathvl.semantic.openai`) are loaded on demand by :func:`make_backend`.
Their exceptions (``UnknownBackend``, ``BackendUnavailable``, ``InvalidPrompt``) are
in :mod:`breathvl.errors`.
"""

from breathvl.semantic.backend import (
    SemanticBackend,
    backend_names,
    make_backend,
    register_backend,
)
from breathvl.semantic.consistency import (
    ConsistencyResult,
    check_consistency,
    keep_landmarks,
    landmark_consistency_mask,
    semantic_initial_pose,
)
from breathvl.semantic.context import MotionContext, MotionHistory
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal

__all__ = [
    "ConsistencyResult",
    "MotionContext",
    "MotionHistory",
    "ProposedLandmark",
    "SemanticBackend",
    "SemanticProposal",
    "backend_names",
    "check_consistency",
    "keep_landmarks",
    "landmark_consistency_mask",
    "make_backend",
    "register_backend",
    "semantic_initial_pose",
]
