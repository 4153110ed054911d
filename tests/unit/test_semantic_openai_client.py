"""The openai backend's transport without a network (httpx.MockTransport, a fake
clock): the request body, what each kind of response becomes, the retries, the
circuit breaker, the counters and the configuration (environment, key file, the key
kept out of reprs)."""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from breathvl.errors import BackendUnavailable, BadFrame
from breathvl.geometry import Intrinsics
from breathvl.semantic.backend import make_backend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.openai.backend import ASSUMED_CONFIDENCE, OpenAIBackend
from breathvl.semantic.openai.client import OpenAIClient
from breathvl.semantic.openai.config import OpenAIConfig, redact_url
from tests.conftest import y_tree

K = Intrinsics(fx=80.0, fy=80.0, cx=80.0, cy=60.0, width=160, height=120)
AMAP: Any = SimpleNamespace(tree=y_tree())  # the backend reads only the tree's names
FRAME = np.full((120, 160, 3), 90, np.uint8)
ANSWER = {"landmarks": [{"name": "RMB", "x": 224.0, "y": 112.0}], "branch": "Trachea",
          "insertion_depth": 0.6, "description": "the carina"}


def completion(content: str | None, finish: str = "stop", **message: Any) -> dict[str, Any]:
    return {"id": "c1", "object": "chat.completion", "model": "m",
            "choices": [{"index": 0, "finish_reason": finish,
                         "message": {"role": "assistant", "content": content, **message}}],
            "usage": {"prompt_tokens": 300, "completion_tokens": 40, "total_tokens": 340}}


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s


def backend(handler: Callable[[httpx.Request], httpx.Response], clock: Clock | None = None,
            **config: Any) -> OpenAIBackend:
    clock = clock or Clock()
    cfg = OpenAIConfig.resolve({"base_url": "http://vlm.test/v1", "model": "brea-vl",
                                "backoff_s": 0.1, **config})
    client = OpenAIClient(cfg, transport=httpx.MockTransport(handler), clock=clock,
                          sleep=clock.sleep)
    return OpenAIBackend(AMAP, K, client)


def test_the_request_is_an_openai_chat_completion_with_a_448_jpeg_and_the_schema() -> None:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=completion(json.dumps(ANSWER)))

    b = backend(handler, api_key="sk-secret-1234")
    ctx = MotionContext(("Trachea", "RMB"))
    p = b.propose(FRAME, 7, ctx)
    assert p.rejected is None and p.branch == "Trachea" and p.insertion_depth == 0.6
    # (224, 112) of 448 px -> (80, 30) of 160 x 120
    assert [(lm.name, lm.x, lm.y) for lm in p.landmarks] == [("RMB", 80.0, 30.0)]
    assert p.confidence == ASSUMED_CONFIDENCE and p.frame == 7 and p.backend == "openai"
    (req,) = seen
    assert req.method == "POST" and str(req.url) == "http://vlm.test/v1/chat/completions"
    assert req.headers["authorization"] == "Bearer sk-secret-1234"
    body = json.loads(req.content)
    assert body["model"] == "brea-vl" and body["temperature"] == 0
    assert body["max_tokens"] == 512 and body["logprobs"] is True
    rf = body["response_format"]
    assert rf["type"] == "json_schema" and rf["json_schema"]["strict"] is True
    assert rf["json_schema"]["name"] == "brea_vl_answer"
    assert rf["json_schema"]["schema"]["properties"]["branch"]["enum"] == ["Trachea", "RMB",
                                                                          "LMB"]
    image, text = body["messages"][-1]["content"]
    assert image["type"] == "image_url" and text["type"] == "text"
    prefix = "data:image/jpeg;base64,"
    assert image["image_url"]["url"].startswith(prefix)
    jpeg = base64.b64decode(image["image_url"]["url"][len(prefix):])
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (448, 448, 3) and abs(float(decoded.mean()) - 90) < 3
    assert ctx.text() in text["text"]


@pytest.mark.parametrize(("response", "reason"), [
    (httpx.Response(200, json=completion('{"branch": "RM', finish="length")), "truncated"),
    (httpx.Response(200, json=completion(None, refusal="I cannot help")), "refused"),
    (httpx.Response(200, json=completion("", finish="content_filter")), "refused"),
    (httpx.Response(200, json=completion(None)), "empty_answer"),
    (httpx.Response(200, json=completion("not json at all")), "malformed_json"),
    (httpx.Response(200, json=completion('{"branch": "RMB"}')), "off_schema"),
    (httpx.Response(200, json=completion(json.dumps({**ANSWER, "branch": "RB4"}))),
     "unknown_branch"),
    (httpx.Response(200, json={"choices": []}), "bad_response"),
    (httpx.Response(200, text="<html>proxy login</html>"), "bad_response"),
    (httpx.Response(400, json={"error": {"message": "bad schema"}}), "http_400"),
    (httpx.Response(500, text="boom"), "http_500"),
])
def test_every_bad_response_is_a_rejected_proposal(response: httpx.Response,
                                                   reason: str) -> None:
    b = backend(lambda r: response)
    p = b.propose(FRAME, 3, None)
    assert p.rejected == reason and p.branch is None and p.confidence == 0.0
    assert p.frame == 3 and p.backend == "openai" and p.description
    assert b.stats.rejects == {reason: 1} and b.stats.answers == 0


def test_503_and_429_are_retried_with_backoff_then_answered() -> None:
    replies = [httpx.Response(503), httpx.Response(429, headers={"Retry-After": "0.3"}),
               httpx.Response(200, json=completion(json.dumps(ANSWER)))]
    clock = Clock()
    b = backend(lambda r: replies.pop(0), clock)
    p = b.propose(FRAME, 0, None)
    assert p.rejected is None
    assert clock.sleeps == pytest.approx([0.1, 0.3])  # backoff, then Retry-After
    s = b.stats
    assert (s.requests, s.retries, s.answers) == (3, 2, 1)
    assert (s.prompt_tokens, s.completion_tokens) == (300, 40)


def test_retries_are_bounded_and_never_pass_the_deadline() -> None:
    clock = Clock()
    b = backend(lambda r: httpx.Response(503), clock, max_retries=2)
    assert b.propose(FRAME, 0, None).rejected == "http_503"
    assert b.stats.requests == 3 and clock.sleeps == pytest.approx([0.1, 0.2])
    clock = Clock()
    b = backend(lambda r: httpx.Response(503, headers={"Retry-After": "60"}), clock,
                timeout_s=5.0)
    assert b.propose(FRAME, 0, None).rejected == "http_503"
    assert b.stats.requests == 1 and clock.sleeps == []  # 60 s would pass the 5 s deadline


def test_connect_errors_are_retried_but_a_read_timeout_is_not() -> None:
    calls: list[int] = []

    def refuse(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        raise httpx.ConnectError("refused", request=request)

    b = backend(refuse, max_retries=2)
    assert b.propose(FRAME, 0, None).rejected == "connect_error" and len(calls) == 3

    calls.clear()

    def slow(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        raise httpx.ReadTimeout("slow", request=request)

    b = backend(slow, max_retries=2)
    assert b.propose(FRAME, 0, None).rejected == "timeout" and len(calls) == 1


def test_the_breaker_opens_after_n_failures_and_then_costs_no_request() -> None:
    clock = Clock()
    calls: list[int] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return httpx.Response(500)

    b = backend(handler, clock, breaker_failures=3, breaker_cooldown_s=30.0)
    for _ in range(3):
        assert b.propose(FRAME, 0, None).rejected == "http_500"
    assert b.stats.circuit_open and b.stats.circuit_opened == 1
    for i in range(20):
        assert b.propose(FRAME, i, None).rejected == "circuit_open"
    assert len(calls) == 3 and b.stats.rejects == {"http_500": 3, "circuit_open": 20}


def test_the_breaker_probes_after_the_cool_down_and_closes_on_success() -> None:
    clock = Clock()
    healthy = {"ok": False}

    def handler(request: httpx.Request) -> httpx.Response:
        if healthy["ok"]:
            return httpx.Response(200, json=completion(json.dumps(ANSWER)))
        return httpx.Response(500)

    b = backend(handler, clock, breaker_failures=2, breaker_cooldown_s=10.0)
    for _ in range(2):
        b.propose(FRAME, 0, None)
    clock.t += 9.0
    assert b.propose(FRAME, 0, None).rejected == "circuit_open"
    clock.t += 1.0  # cool-down over: one probe, still failing -> open again
    assert b.propose(FRAME, 0, None).rejected == "http_500"
    assert b.propose(FRAME, 0, None).rejected == "circuit_open"
    assert b.stats.requests == 3
    clock.t += 10.0
    healthy["ok"] = True
    assert b.propose(FRAME, 0, None).rejected is None  # the probe succeeds: closed
    assert not b.stats.circuit_open
    assert b.propose(FRAME, 1, None).rejected is None
    assert b.stats.circuit_opened == 1


def test_bad_answers_from_a_live_server_do_not_open_the_breaker() -> None:
    b = backend(lambda r: httpx.Response(200, json=completion("{oops")), breaker_failures=1)
    for _ in range(3):
        assert b.propose(FRAME, 0, None).rejected == "malformed_json"
    assert not b.stats.circuit_open and b.stats.requests == 3


def test_confidence_comes_from_logprobs_when_the_server_sends_them() -> None:
    content = json.dumps(ANSWER)
    i = content.index('"Trachea"') + 1
    tokens = [content[:i], content[i:i + 7], content[i + 7:]]
    logprobs = {"content": [{"token": t, "logprob": lp, "top_logprobs": []}
                            for t, lp in zip(tokens, (-0.05, -0.4, -2.0), strict=True)]}
    reply = completion(content)
    reply["choices"][0]["logprobs"] = logprobs
    p = backend(lambda r: httpx.Response(200, json=reply)).propose(FRAME, 0, None)
    assert p.confidence == pytest.approx(np.exp(-0.4))


def test_a_malformed_frame_raises_bad_frame_and_sends_nothing() -> None:
    calls: list[int] = []
    b = backend(lambda r: calls.append(1) or httpx.Response(500))
    with pytest.raises(BadFrame):
        b.propose(FRAME[:100], 0, None)
    assert calls == []


def test_configuration_comes_from_options_over_the_environment(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    env = {"BREATHVL_VLM_BASE_URL": "http://env:8000/v1/", "BREATHVL_VLM_MODEL": "env-model",
           "BREATHVL_VLM_TIMEOUT_S": "2.5", "BREATHVL_VLM_API_KEY": "sk-env-key"}
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    c = OpenAIConfig.resolve({"model": "cli-model", "base_url": None})
    assert (c.base_url, c.model, c.timeout_s) == ("http://env:8000/v1", "cli-model", 2.5)
    assert c.chat_url == "http://env:8000/v1/chat/completions"
    key = tmp_path / "key"
    key.write_text("sk-from-file\n")
    c = OpenAIConfig.resolve({"api_key_file": key})
    assert c.api_key == "sk-from-file"  # the file wins
    assert "sk-" not in repr(c) and "sk-" not in repr(OpenAIClient(c))
    monkeypatch.setenv("BREATHVL_VLM_TIMEOUT_S", "soon")
    with pytest.raises(BackendUnavailable, match="TIMEOUT_S must be a number"):
        OpenAIConfig.resolve({})
    monkeypatch.setenv("BREATHVL_VLM_TIMEOUT_S", env["BREATHVL_VLM_TIMEOUT_S"])
    with pytest.raises(BackendUnavailable, match="cannot read the API key file"):
        OpenAIConfig.resolve({"api_key_file": tmp_path / "nope"})
    with pytest.raises(BackendUnavailable, match="unknown openai backend options"):
        OpenAIConfig.resolve({"modle": "x"})
    with pytest.raises(BackendUnavailable, match="out of range: timeout_s"):
        OpenAIConfig.resolve({"timeout_s": 0})


def test_a_missing_base_url_or_model_names_the_variables(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    monkeypatch.delenv("BREATHVL_VLM_BASE_URL", raising=False)
    monkeypatch.delenv("BREATHVL_VLM_MODEL", raising=False)
    with pytest.raises(BackendUnavailable,
                       match="BREATHVL_VLM_BASE_URL and BREATHVL_VLM_MODEL") as err:
        make_backend("openai", AMAP, K)
    assert "openai" in str(err.value) and "--base-url" in str(err.value)
    with pytest.raises(BackendUnavailable, match="set BREATHVL_VLM_MODEL "):
        make_backend("openai", AMAP, K, base_url="http://127.0.0.1:1/v1")
    with pytest.raises(BackendUnavailable, match="http"):
        OpenAIConfig.resolve({"base_url": "vllm:8000", "model": "m"})
    assert redact_url("http://user:pw@host:8000/v1") == "http://***@host:8000/v1"
