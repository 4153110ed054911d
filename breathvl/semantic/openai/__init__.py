"""The ``openai`` semantic backend: BREA-VL served by an OpenAI-compatible engine.

Hospitals serve their fine-tuned checkpoint (InternVL3.5-1B in the paper) with an
existing engine (vLLM, LMDeploy, SGLang); each has ``POST /v1/chat/completions``
taking images. The package, one job per module:

- :mod:`~breathvl.semantic.openai.config`: the ``BREATHVL_VLM_*`` settings
  (:class:`OpenAISettings`, the one reader of those variables) and the checked
  :class:`OpenAIConfig` a client runs with;
- :mod:`~breathvl.semantic.openai.client`: the HTTP transport (:class:`OpenAIClient`:
  connection pool, deadline, retries, circuit breaker, counters :class:`VlmStats`);
- :mod:`~breathvl.semantic.openai.backend`: :class:`OpenAIBackend`, the
  :class:`~breathvl.semantic.backend.SemanticBackend` (request, answer, proposal).

What the model sees and answers (the answer schema, its parsing and checks, the
frame's encoding) is :mod:`breathvl.semantic.answer`, shared with ``breathvl vqa
export``; the prompt files are :mod:`breathvl.semantic.prompts`.
"""

from breathvl.semantic.openai.backend import ASSUMED_CONFIDENCE, REJECT_REASONS, OpenAIBackend
from breathvl.semantic.openai.client import OpenAIClient, VlmStats
from breathvl.semantic.openai.config import OpenAIConfig, OpenAISettings, redact_url

__all__ = [
    "ASSUMED_CONFIDENCE",
    "REJECT_REASONS",
    "OpenAIBackend",
    "OpenAIClient",
    "OpenAIConfig",
    "OpenAISettings",
    "VlmStats",
    "redact_url",
]
