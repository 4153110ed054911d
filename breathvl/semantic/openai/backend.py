"""The ``openai`` semantic backend: one frame -> one chat completion -> one proposal.

Per frame the backend (:class:`OpenAIBackend`):

1. resizes the frame to 448×448 (:data:`~breathvl.semantic.answer.MODEL_IMAGE_SIZE`,
   aspect ratio not kept), encodes it as JPEG and sends it as a
   ``data:image/jpeg;base64,...`` URL in an ``image_url`` content part
   (:func:`~breathvl.semantic.answer.encode_frame`), followed by the text part of the
   prompt file (:mod:`breathvl.semantic.prompts`): the three tasks and the
   motion-context sentence;
2. asks for structured output, ``response_format: {"type": "json_schema",
   "json_schema": {"name", "schema", "strict": true}}`` with the answer schema of
   :func:`~breathvl.semantic.answer.answer_json_schema` (the patient's branch names
   as an enum), ``temperature: 0``, ``max_tokens``, ``logprobs: true``, through the
   shared :class:`~breathvl.semantic.openai.client.OpenAIClient`;
3. validates the answer (:func:`~breathvl.semantic.answer.parse_answer`): pydantic,
   then the tree and the image.

Whatever goes wrong becomes a rejected proposal (:meth:`SemanticProposal.rejection`)
whose ``rejected`` is one of :data:`REJECT_REASONS` (``http_<status>`` for an HTTP
error) and whose ``description`` says more; nothing but a malformed frame
(``BadFrame``) raises out of :meth:`OpenAIBackend.propose`.

**Confidence.** The answer schema has no confidence field (a model fine-tuned on
ground-truth answers has nothing to learn one from). The backend asks for
``logprobs`` and takes the probability the server reports for the tokens of the
``branch`` value (:func:`~breathvl.semantic.answer.branch_confidence`); when the
server sends no usable logprobs the confidence is :data:`ASSUMED_CONFIDENCE` (0.75:
above the tracker's 0.5 gate, so such an answer is judged by the tree checks of the
consistency test alone).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from breathvl.perception.base import check_frame
from breathvl.semantic.answer import (
    Rejection,
    answer_json_schema,
    branch_confidence,
    encode_frame,
    parse_answer,
)
from breathvl.semantic.context import MotionContext
from breathvl.semantic.openai.client import OpenAIClient, VlmStats
from breathvl.semantic.proposal import SemanticProposal

if TYPE_CHECKING:
    from breathvl.airway.map import AirwayMap
    from breathvl.geometry import Intrinsics

NAME = "openai"

ASSUMED_CONFIDENCE = 0.75
"""Confidence of a valid answer when the server reports no logprobs."""

REJECT_REASONS = (
    "circuit_open",        # the breaker is open: no request was sent
    "timeout",             # no complete answer within the deadline
    "connect_error",       # the server could not be reached (after retries)
    "transport_error",     # the connection broke mid-request
    "bad_response",        # HTTP 200 but not a chat completion (no choices, not JSON)
    "response_too_large",  # more than MAX_RESPONSE_BYTES
    "truncated",           # finish_reason "length": the answer was cut at max_tokens
    "refused",             # message.refusal, or finish_reason "content_filter"
    "empty_answer",        # no content
    "malformed_json",      # content is not JSON
    "off_schema",          # JSON, but not the answer schema
    "unknown_branch",      # the branch is not in this patient's tree
)
"""The ``rejected`` reasons of this backend, besides ``http_<status>``."""


class OpenAIBackend:
    """Semantic proposals from a vision-language model behind an OpenAI-compatible
    ``/v1/chat/completions`` (see the module docstring).

    Args:
        amap: the patient's airway map (its tree's branch names are the schema's enum).
        intrinsics: the scope's camera (frames must have its size).
        client: the model server, with its configuration and prompt (shared by the
            backends of every patient; ``make_backend("openai", ...)`` makes one from
            options over the ``BREATHVL_VLM_*`` environment).
    """

    name = NAME

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, client: OpenAIClient) -> None:
        self.client = client
        self.intrinsics = intrinsics
        self.branch_names: tuple[str, ...] = tuple(amap.tree.names)
        self._names = frozenset(self.branch_names)
        cfg, prompt = self.client.config, self.client.prompt
        self._request: dict[str, Any] = {
            "model": cfg.model,
            "response_format": {"type": "json_schema", "json_schema": {
                "name": prompt.schema_name, "schema": answer_json_schema(self.branch_names),
                "strict": True}},
            "temperature": 0,
            "max_tokens": cfg.max_tokens,
        }
        if cfg.logprobs:
            self._request["logprobs"] = True

    @property
    def stats(self) -> VlmStats:
        """The client's counters (shared with every backend using the same client)."""
        return self.client.stats()

    def request_body(self, frame: NDArray[np.uint8], context: MotionContext | None
                     ) -> dict[str, Any]:
        """The chat-completions request for one frame (already size-checked)."""
        image = encode_frame(frame, self.client.config.jpeg_quality)
        return {**self._request,
                "messages": self.client.prompt.messages(image, context, self.branch_names)}

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        """See :class:`breathvl.semantic.backend.SemanticBackend`. Raises BadFrame."""
        t0 = time.perf_counter()
        k = self.intrinsics
        frame = check_frame(frame, k.width, k.height)

        def reject(reason: str, detail: str) -> SemanticProposal:
            self.client.count_reject(reason)
            return SemanticProposal.rejection(reason, frame_index,
                                              (time.perf_counter() - t0) * 1e3, NAME,
                                              description=detail)

        if not self.client.allow():
            return reject("circuit_open", "the model server failed repeatedly; not asked "
                          f"again for {self.client.config.breaker_cooldown_s:g} s")
        try:
            body = self.request_body(frame, context)
        except BaseException:
            self.client.abandon()  # a probe that never went out must not block the next
            raise
        result = self.client.complete(body)
        if result.completion is None:
            return reject(result.reason or "bad_response", result.detail)
        if not result.completion.choices:
            return reject("bad_response", "the completion has no choices")
        choice = result.completion.choices[0]
        if choice.finish_reason == "length":
            return reject("truncated", f"the answer was cut at max_tokens="
                          f"{self.client.config.max_tokens}")
        if choice.message.refusal or choice.finish_reason == "content_filter":
            refusal = " ".join((choice.message.refusal or "content filter").split())[:200]
            return reject("refused", f"the model refused: {refusal}")
        content = choice.message.content
        parsed = parse_answer(content, self._names, k.width, k.height)
        if isinstance(parsed, Rejection):
            return reject(parsed.reason, parsed.detail)
        confidence = branch_confidence(content or "", choice.logprobs)
        self.client.count_answer(parsed.dropped, parsed.depth_clamped)
        return SemanticProposal(
            branch=parsed.branch, insertion_depth=parsed.insertion_depth,
            landmarks=parsed.landmarks, description=parsed.description,
            confidence=ASSUMED_CONFIDENCE if confidence is None else confidence,
            frame=frame_index, latency_ms=(time.perf_counter() - t0) * 1e3, backend=NAME)
