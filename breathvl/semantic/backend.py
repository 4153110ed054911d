"""Semantic backends: frame + motion context -> :class:`SemanticProposal`.

A backend is anything with a ``name`` and a ``propose`` method (the
:class:`SemanticBackend` protocol). :func:`make_backend` builds one by name for a
patient's map and the scope's camera; new backends (an OpenAI-compatible VLM
server, ...) register a factory with :func:`register_backend` and need nothing
from the others.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import UnknownBackend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal

if TYPE_CHECKING:
    from breathvl.airway.map import AirwayMap
    from breathvl.geometry import Intrinsics
    from breathvl.semantic.openai.client import OpenAIClient


class SemanticBackend(Protocol):
    """The slow loop's model: one frame (plus where the scope has been) -> proposal."""

    name: str

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        """Propose branch, insertion depth and landmarks for one frame.

        Args:
            frame: (H, W, 3) uint8 RGB as sent by the scope (distorted).
            frame_index: index of ``frame`` in the stream; copied to the proposal.
            context: the motion context built from *estimated* poses; ``None`` (or
                an empty context) means none is available (the ablation).
        Returns:
            the proposal; a backend that cannot answer returns a proposal with
            ``rejected`` set rather than raising. Raises BadFrame on a malformed
            frame.
        """
        ...


BackendFactory = Callable[..., SemanticBackend]
"""``factory(amap, intrinsics, **options) -> SemanticBackend``."""


def _atlas(amap: AirwayMap, intrinsics: Intrinsics, **options: Any) -> SemanticBackend:
    from breathvl.semantic.atlas import AtlasBackend

    return AtlasBackend(amap, intrinsics, **options)


def _openai(amap: AirwayMap, intrinsics: Intrinsics, client: OpenAIClient | None = None,
            **options: Any) -> SemanticBackend:
    """A model behind an OpenAI-compatible server (:mod:`breathvl.semantic.openai`):
    ``client=`` a shared ``OpenAIClient``, or options named as the
    :class:`~breathvl.semantic.openai.config.OpenAISettings` fields without their
    ``vlm_`` prefix (``base_url``, ``model``, ``api_key_file``, ...) over the
    ``BREATHVL_VLM_*`` environment.

    Raises:
        BackendUnavailable: both a client and options, no base URL or model, bad
            settings, a bad prompt file.
    """
    from breathvl.errors import BackendUnavailable
    from breathvl.semantic.openai.backend import OpenAIBackend
    from breathvl.semantic.openai.client import OpenAIClient
    from breathvl.semantic.openai.config import OpenAIConfig

    if client is not None and options:
        raise BackendUnavailable("give the openai backend either a client or options, "
                                 f"not both (options: {sorted(options)})")
    if client is None:
        client = OpenAIClient(OpenAIConfig.resolve(options))
    return OpenAIBackend(amap, intrinsics, client)


def _atlas_openai(amap: AirwayMap, intrinsics: Intrinsics, client: OpenAIClient | None = None,
                  vlm_weight: float | None = None, atlas: SemanticBackend | None = None,
                  **options: Any) -> SemanticBackend:
    """The atlas and a VLM together (:mod:`breathvl.semantic.fused`): the options the
    ``openai`` backend takes (``base_url``, ``model``, ...; or ``client=``) go to it,
    the others to the atlas (or ``atlas=`` an atlas already built);
    ``vlm_weight`` the VLM's exponent.

    Raises:
        BackendUnavailable: as the ``openai`` backend's factory; a bad weight.
    """
    from breathvl.semantic.fused import DEFAULT_VLM_WEIGHT, FusedBackend
    from breathvl.semantic.openai.config import OPTIONS

    vlm_options = {k: v for k, v in options.items() if k in OPTIONS}
    atlas_options = {k: v for k, v in options.items() if k not in OPTIONS}
    if atlas is None:
        atlas = _atlas(amap, intrinsics, **atlas_options)
    vlm = _openai(amap, intrinsics, client=client, **vlm_options)
    weight = DEFAULT_VLM_WEIGHT if vlm_weight is None else vlm_weight
    return FusedBackend(atlas, vlm, tuple(amap.tree.names), weight)


ATLAS_BACKENDS = ("atlas", "atlas+openai")
"""The backends that hold the patient's atlas (and take its options)."""
VLM_BACKENDS = ("openai", "atlas+openai")
"""The backends that ask a model server (and take the ``openai`` backend's options)."""

_REGISTRY: dict[str, BackendFactory] = {"atlas": _atlas, "openai": _openai,
                                        "atlas+openai": _atlas_openai}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Make ``make_backend(name, ...)`` call ``factory`` (replaces an existing one)."""
    _REGISTRY[name] = factory


def backend_names() -> tuple[str, ...]:
    """The names :func:`make_backend` knows, sorted."""
    return tuple(sorted(_REGISTRY))


def make_backend(name: str, amap: AirwayMap, intrinsics: Intrinsics,
                 **options: Any) -> SemanticBackend:
    """The semantic backend ``name`` for one patient's map and the scope's camera.

    Raises:
        UnknownBackend: no backend of that name (the message lists the known ones).
        BackendUnavailable: the backend exists but cannot be used here.
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise UnknownBackend(f"unknown semantic backend {name!r}; known backends: "
                             f"{', '.join(backend_names())}") from None
    return factory(amap, intrinsics, **options)
