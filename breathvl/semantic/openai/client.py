"""The ``openai`` backend's transport: one model server behind ``POST
{base_url}/chat/completions``, with retries, a deadline, a circuit breaker and counters.

:class:`OpenAIClient` (one per server, shared by the backends of every patient): one
``httpx.Client`` (keep-alive connections reused); a deadline of ``timeout_s`` per
frame covering every attempt; retries only where the request cannot have been
processed twice: connection errors and HTTP 429 / 503 (after ``Retry-After`` seconds
when given, else exponential backoff from ``backoff_s``), at most ``max_retries``,
never past the deadline; a read timeout is not retried.

:class:`CircuitBreaker`: after ``breaker_failures`` consecutive failures of the server
(transport errors, timeouts, HTTP errors, a body that is not a chat completion; not a
bad *answer*, which a healthy server can give) it opens for ``breaker_cooldown_s``:
every frame is then rejected as ``circuit_open`` at once, without encoding the image
or touching the network; after the cool-down one request is let through as a probe,
whose success closes the breaker and whose failure opens it again.

Counters (:class:`VlmStats`) are kept in the client; the vlm service exports them as
Prometheus metrics.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import httpx
from pydantic import BaseModel, ConfigDict, ValidationError

from breathvl.semantic.openai.config import OpenAIConfig, redact_url
from breathvl.semantic.prompts import PromptTemplate, load_prompt

log = logging.getLogger("breathvl.semantic.openai")

MAX_RESPONSE_BYTES = 4 * 1024 * 1024
"""Largest response body read; an answer is a few hundred bytes."""

LATENCY_BUCKETS_S = (0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
"""Upper bounds of the request-latency histogram in :class:`VlmStats`, s."""


# ---- counters ------------------------------------------------------------------------
@dataclass(frozen=True)
class VlmStats:
    """A snapshot of an :class:`OpenAIClient`'s counters (all since it was made).

    Attributes:
        requests: HTTP requests sent, retries included.
        retries: of those, retries.
        answers: frames answered with a valid proposal.
        rejects: rejected frames by reason (the backend's ``REJECT_REASONS``,
            ``http_<status>``).
        prompt_tokens, completion_tokens: sums of the responses' ``usage``.
        latency_buckets_s: upper bounds of the latency histogram, s.
        latency_counts: frames whose exchange with the server (retries included)
            took at most each bound, per bucket (not cumulative), plus one overflow.
        latency_sum_s, latency_count: total and number of those exchanges.
        landmarks_dropped: landmarks dropped from valid answers, by cause
            (``unknown_name``, ``outside_image``).
        depth_clamped: valid answers whose insertion depth was outside [0, 1].
        circuit_open: the breaker is open (or half-open) now.
        circuit_opened: how many times it opened.
    """

    requests: int = 0
    retries: int = 0
    answers: int = 0
    rejects: dict[str, int] = field(default_factory=dict)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_buckets_s: tuple[float, ...] = LATENCY_BUCKETS_S
    latency_counts: tuple[int, ...] = (0,) * (len(LATENCY_BUCKETS_S) + 1)
    latency_sum_s: float = 0.0
    latency_count: int = 0
    landmarks_dropped: dict[str, int] = field(default_factory=dict)
    depth_clamped: int = 0
    circuit_open: bool = False
    circuit_opened: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _Counters:
    """The mutable counters behind :class:`VlmStats` (callers hold the client's lock)."""

    def __init__(self) -> None:
        self.requests = self.retries = self.answers = 0
        self.prompt_tokens = self.completion_tokens = 0
        self.rejects: dict[str, int] = {}
        self.landmarks_dropped: dict[str, int] = {}
        self.depth_clamped = 0
        self.latency = [0] * (len(LATENCY_BUCKETS_S) + 1)
        self.latency_sum = 0.0
        self.latency_count = 0

    def observe_latency(self, seconds: float) -> None:
        i = next((j for j, b in enumerate(LATENCY_BUCKETS_S) if seconds <= b),
                 len(LATENCY_BUCKETS_S))
        self.latency[i] += 1
        self.latency_sum += seconds
        self.latency_count += 1


# ---- circuit breaker -----------------------------------------------------------------
class CircuitBreaker:
    """Closed -> (``failures`` consecutive failures) -> open for ``cooldown_s`` ->
    half-open: one probe; its success closes, its failure opens again.

    Not thread-safe by itself: :class:`OpenAIClient` calls it under its lock.
    """

    def __init__(self, failures: int, cooldown_s: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.failures = failures
        self.cooldown_s = cooldown_s
        self.clock = clock
        self.consecutive = 0
        self.open_until: float | None = None
        self.probing = False
        self.opened = 0

    @property
    def is_open(self) -> bool:
        """Open or half-open (a request would be refused or is the probe)."""
        return self.open_until is not None

    def allow(self) -> bool:
        """May a request go out now? (After the cool-down the first caller gets True
        and is the probe; the others get False until it reports.)"""
        if self.open_until is None:
            return True
        if self.probing or self.clock() < self.open_until:
            return False
        self.probing = True
        return True

    def success(self) -> None:
        if self.open_until is not None:
            log.warning("model server answers again: circuit breaker closed")
        self.consecutive, self.open_until, self.probing = 0, None, False

    def failure(self, reason: str) -> None:
        self.consecutive += 1
        if self.probing or (self.open_until is None and self.consecutive >= self.failures):
            if not self.probing:
                self.opened += 1
                log.warning("model server failing: circuit breaker open",
                            extra={"reason": reason, "failures": self.consecutive,
                                   "cooldown_s": self.cooldown_s})
            self.open_until = self.clock() + self.cooldown_s
            self.probing = False


# ---- the HTTP client -----------------------------------------------------------------
class _Message(BaseModel):
    model_config = ConfigDict(extra="allow")
    content: str | None = None
    refusal: str | None = None


class _Choice(BaseModel):
    model_config = ConfigDict(extra="allow")
    message: _Message
    finish_reason: str | None = None
    logprobs: dict[str, Any] | None = None


class _Usage(BaseModel):
    model_config = ConfigDict(extra="allow")
    prompt_tokens: int = 0
    completion_tokens: int = 0


class ChatCompletion(BaseModel):
    """The part of an OpenAI chat completion the backend reads."""

    model_config = ConfigDict(extra="allow")
    choices: list[_Choice]
    usage: _Usage | None = None


@dataclass(frozen=True)
class ChatResult:
    """What one request came to: a completion, or the reason there is none."""

    completion: ChatCompletion | None
    reason: str | None = None
    detail: str = ""


class OpenAIClient:
    """One model server: the connection pool, the retries, the circuit breaker, the
    counters and the prompt. Thread-safe; share one between the backends of every
    patient (the vlm service does).

    Args:
        config: see :class:`OpenAIConfig`.
        transport: an ``httpx`` transport (tests); ``None`` = a real connection pool.
        clock, sleep: monotonic time and sleeping (tests).

    Raises:
        InvalidPrompt: the configured prompt file is unusable.
    """

    def __init__(self, config: OpenAIConfig, transport: httpx.BaseTransport | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.config = config
        self.prompt: PromptTemplate = load_prompt(config.prompt_file)
        headers = {"Accept": "application/json"}
        if config.api_key:
            headers["Authorization"] = f"Bearer {config.api_key}"
        self._http = httpx.Client(
            transport=transport, headers=headers, follow_redirects=False,
            timeout=httpx.Timeout(config.timeout_s, connect=config.connect_timeout_s),
            limits=httpx.Limits(max_connections=16, max_keepalive_connections=8,
                                keepalive_expiry=60.0))
        self._clock = clock
        self._sleep = sleep
        self._lock = threading.Lock()
        self._counters = _Counters()
        self.breaker = CircuitBreaker(config.breaker_failures, config.breaker_cooldown_s, clock)

    def __repr__(self) -> str:
        return f"OpenAIClient({redact_url(self.config.base_url)!r}, model={self.config.model!r})"

    def close(self) -> None:
        self._http.close()

    def stats(self) -> VlmStats:
        with self._lock:
            c = self._counters
            return VlmStats(
                requests=c.requests, retries=c.retries, answers=c.answers,
                rejects=dict(c.rejects), prompt_tokens=c.prompt_tokens,
                completion_tokens=c.completion_tokens, latency_counts=tuple(c.latency),
                latency_sum_s=c.latency_sum, latency_count=c.latency_count,
                landmarks_dropped=dict(c.landmarks_dropped), depth_clamped=c.depth_clamped,
                circuit_open=self.breaker.is_open, circuit_opened=self.breaker.opened)

    # -- what the backend reports back ----------------------------------------------
    def count_reject(self, reason: str) -> None:
        with self._lock:
            self._counters.rejects[reason] = self._counters.rejects.get(reason, 0) + 1

    def count_answer(self, dropped: Mapping[str, int], depth_clamped: bool) -> None:
        with self._lock:
            c = self._counters
            c.answers += 1
            c.depth_clamped += int(depth_clamped)
            for cause, n in dropped.items():
                if n:
                    c.landmarks_dropped[cause] = c.landmarks_dropped.get(cause, 0) + n

    def allow(self) -> bool:
        """Whether the breaker lets a request out now (False: reject at once). A True
        must be followed by :meth:`complete`, which reports the outcome."""
        with self._lock:
            return self.breaker.allow()

    def abandon(self) -> None:
        """The request :meth:`allow` let out will not be sent after all."""
        with self._lock:
            self.breaker.probing = False

    # -- the server's state -----------------------------------------------------------
    def check_server(self, timeout_s: float = 1.0) -> str:
        """``ok`` when ``GET {base_url}/models`` answers within ``timeout_s`` and lists
        the configured model, else why not (one line): what the vlm service reports
        as its model server's state. Not counted, not seen by the breaker."""
        url = f"{self.config.base_url}/models"
        try:
            r = self._http.get(url, timeout=httpx.Timeout(timeout_s))
        except (httpx.ConnectError, httpx.ConnectTimeout) as e:
            return f"unreachable: {type(e).__name__}"
        except httpx.HTTPError as e:
            return f"no answer: {type(e).__name__}"
        if r.status_code != 200:
            return f"GET /models: HTTP {r.status_code}"
        try:
            data = r.json().get("data")
            ids = [str(m.get("id")) for m in data] if isinstance(data, list) else None
        except (ValueError, AttributeError):
            ids = None
        if ids is None:
            return "GET /models: not an OpenAI model list"
        if self.config.model not in ids:
            shown = ", ".join(ids[:5]) or "none"
            return f"the server does not list model {self.config.model!r} (it lists {shown})"
        return "ok"

    # -- one request ----------------------------------------------------------------
    def complete(self, body: dict[str, Any]) -> ChatResult:
        """POST ``body`` to ``{base_url}/chat/completions`` with the retries and the
        deadline of the module docstring; reports the outcome to the breaker."""
        t0 = self._clock()
        result = self._exchange(body, t0 + self.config.timeout_s)
        with self._lock:
            self._counters.observe_latency(self._clock() - t0)
            if result.completion is not None:
                usage = result.completion.usage
                if usage is not None:
                    self._counters.prompt_tokens += max(0, usage.prompt_tokens)
                    self._counters.completion_tokens += max(0, usage.completion_tokens)
                self.breaker.success()
            else:
                self.breaker.failure(result.reason or "unknown")
        return result

    def _exchange(self, body: dict[str, Any], deadline: float) -> ChatResult:
        cfg = self.config
        attempt = 0
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0:
                return ChatResult(None, "timeout", f"no answer within {cfg.timeout_s:g} s")
            timeout = httpx.Timeout(remaining, connect=min(cfg.connect_timeout_s, remaining))
            retry_after: float | None = None
            with self._lock:
                self._counters.requests += 1
                self._counters.retries += int(attempt > 0)
            try:
                with self._http.stream("POST", cfg.chat_url, json=body, timeout=timeout) as r:
                    if r.status_code in (429, 503):
                        retry_after = _retry_after(r.headers.get("retry-after"))
                        failure = ChatResult(None, f"http_{r.status_code}",
                                             _error_detail(r, deadline, self._clock))
                    elif not 200 <= r.status_code < 300:
                        return ChatResult(None, f"http_{r.status_code}",
                                          _error_detail(r, deadline, self._clock))
                    else:
                        return self._read_completion(r, deadline)
            except (httpx.ConnectError, httpx.ConnectTimeout) as e:
                failure = ChatResult(None, "connect_error", f"cannot connect to "
                                     f"{redact_url(cfg.base_url)}: {type(e).__name__}")
            except httpx.TimeoutException as e:  # read/write/pool: maybe processed, no retry
                return ChatResult(None, "timeout", f"{type(e).__name__} after "
                                  f"{cfg.timeout_s - max(0.0, deadline - self._clock()):.2f} s")
            except httpx.HTTPError as e:
                return ChatResult(None, "transport_error", type(e).__name__)
            if attempt >= cfg.max_retries:
                return failure
            wait = retry_after if retry_after is not None else cfg.backoff_s * 2 ** attempt
            if self._clock() + wait >= deadline:
                return failure
            self._sleep(wait)
            attempt += 1

    def _read_completion(self, r: httpx.Response, deadline: float) -> ChatResult:
        raw = _read_body(r, deadline, self._clock)
        if raw is None:
            return ChatResult(None, "timeout", "the response did not arrive within the "
                              f"{self.config.timeout_s:g} s deadline")
        if len(raw) > MAX_RESPONSE_BYTES:
            return ChatResult(None, "response_too_large", f"over {MAX_RESPONSE_BYTES} bytes")
        try:
            return ChatResult(ChatCompletion.model_validate_json(raw))
        except ValidationError as e:
            return ChatResult(None, "bad_response",
                              f"not an OpenAI chat completion ({e.error_count()} errors)")


def _read_body(r: httpx.Response, deadline: float, clock: Callable[[], float]) -> bytes | None:
    """The body, or None when the deadline passes first (read at most one chunk past
    MAX_RESPONSE_BYTES)."""
    chunks, size = [], 0
    for chunk in r.iter_bytes():
        chunks.append(chunk)
        size += len(chunk)
        if clock() > deadline:
            return None
        if size > MAX_RESPONSE_BYTES:
            break
    return b"".join(chunks)


def _error_detail(r: httpx.Response, deadline: float, clock: Callable[[], float]) -> str:
    """A short, single-line excerpt of an error body (the server's own message)."""
    try:
        raw = _read_body(r, deadline, clock) or b""
    except httpx.HTTPError:
        raw = b""
    text = raw[:300].decode("utf-8", errors="replace")
    return f"HTTP {r.status_code}: " + " ".join(text.split())


def _retry_after(value: str | None) -> float | None:
    """Seconds of a ``Retry-After: N`` header (the HTTP-date form is ignored)."""
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return None
    return seconds if math.isfinite(seconds) and seconds >= 0 else None
