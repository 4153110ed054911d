"""VLM (semantic) service settings (``BREATHVL_`` + field name in capitals)."""

from __future__ import annotations

from pydantic import Field

from breathvl.semantic.openai.config import OpenAISettings
from services.common.settings import CommonSettings


class VlmSettings(CommonSettings, OpenAISettings):
    """The common fields, the ``openai`` backend's ``vlm_*`` fields (inherited from
    :class:`breathvl.semantic.openai.config.OpenAISettings`, the one reader of the
    ``BREATHVL_VLM_*`` variables, used only when ``semantic_backend`` is ``openai`` or
    ``atlas+openai``),
    and:

    Attributes:
        vlm_port: gRPC port.
        semantic_backend: a name of :func:`breathvl.semantic.backend.backend_names`
            (``atlas``, the embedded backend that needs no weights, by default;
            ``openai``, a model behind an OpenAI-compatible server, needs
            ``vlm_base_url`` and ``vlm_model``).
        backend_cache_size: per-patient backends (the atlas of each map) kept, LRU.
        workers: concurrent requests.
        atlas_wait_s: a map's atlas that its cache job is still rendering (a session
            opened right after the upload) is waited for up to this long instead
            of being rendered a second time beside the job.
    """

    vlm_port: int = Field(default=50054, ge=0, le=65535)
    semantic_backend: str = "atlas"
    backend_cache_size: int = Field(default=4, ge=1, le=256)
    workers: int = Field(default=2, ge=1, le=64)
    atlas_wait_s: float = Field(default=120.0, ge=0.0, le=600.0)
