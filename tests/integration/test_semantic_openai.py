"""The openai backend against a fake OpenAI-compatible server on loopback (FastAPI +
uvicorn in a thread), the vlm service switched to it by configuration, and
``breathvl track --backend openai`` on a small generated case.

The fake server reads the request the way vLLM and LMDeploy read it (pydantic
models of the fields they take: ``model``, ``messages`` with ``image_url`` and
``text`` content parts, ``response_format`` ``json_schema`` with ``name`` and
``schema``) and records every problem it finds instead of guessing; each test
asserts the list is empty. It answers in the mode the test sets: a well-formed
answer (with logprobs when asked, one token per character, as vLLM sends them),
malformed JSON, an off-schema object, an unknown branch, an out-of-range depth, a
truncated answer, a refusal, a slow answer, or HTTP 500 / 503.
"""

from __future__ import annotations

import asyncio
import base64
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import cv2
import grpc
import numpy as np
import pytest
import redis
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.semantic.backend import make_backend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.openai.backend import OpenAIBackend
from breathvl_wire.v1 import common_pb2, semantic_pb2, semantic_pb2_grpc
from services.common import wire
from services.common.grpc_server import channel, start_server
from services.common.maps import MapStore
from services.vlm.server import SemanticServicer
from services.vlm.settings import VlmSettings

MODEL = "brea-vl-1b"
K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
DATA_URL = re.compile(r"^data:image/jpeg;base64,([A-Za-z0-9+/=]+)$")


# ---- the request as the engines read it -----------------------------------------------
class _ImageURL(BaseModel):
    url: str
    detail: str | None = None


class _Part(BaseModel):
    type: Literal["text", "image_url"]
    text: str | None = None
    image_url: _ImageURL | None = None


class _Message(BaseModel):
    role: Literal["system", "user", "assistant"]
    content: str | list[_Part]


class _JsonSchema(BaseModel):
    name: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    json_schema: dict[str, Any] = Field(alias="schema")
    strict: bool | None = None


class _ResponseFormat(BaseModel):
    type: Literal["json_schema"]
    json_schema: _JsonSchema


class _ChatRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field would be ignored by vLLM
    model: str
    messages: list[_Message]
    response_format: _ResponseFormat
    temperature: float
    max_tokens: int = Field(gt=0)
    logprobs: bool | None = None


class FakeOpenAI:
    """A chat-completions server on 127.0.0.1; ``mode`` picks the answer."""

    def __init__(self, sock: socket.socket | None = None) -> None:
        self.mode = "ok"
        self.delay_s = 0.0
        self.problems: list[str] = []
        self.requests: list[_ChatRequest] = []
        self.texts: list[str] = []
        self.sock = sock or _bound_socket()
        self.port = int(self.sock.getsockname()[1])
        self.app = FastAPI()
        self.app.post("/v1/chat/completions")(self._chat)
        self.app.get("/v1/models")(self._models)
        self.models = [MODEL]
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def start(self) -> FakeOpenAI:
        self.sock.listen(16)
        config = uvicorn.Config(self.app, log_level="warning", lifespan="off",
                                timeout_graceful_shutdown=1, access_log=False)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run,
                                        kwargs={"sockets": [self.sock]}, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self._server.started:
            assert time.monotonic() < deadline, "the fake server did not start"
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.sock.close()

    # -- the endpoints ------------------------------------------------------------------
    async def _models(self) -> JSONResponse:
        return JSONResponse({"object": "list", "data": [
            {"id": m, "object": "model", "owned_by": "test"} for m in self.models]})

    async def _chat(self, request: Request) -> JSONResponse:
        try:
            req = _ChatRequest.model_validate(await request.json())
        except (ValidationError, ValueError) as e:
            self.problems.append(f"request does not parse: {e}")
            return JSONResponse({"error": {"message": "bad request"}}, status_code=400)
        self.requests.append(req)
        enum = self._check(req)
        if self.delay_s:
            await asyncio.sleep(self.delay_s)
        if self.mode in ("500", "503"):
            return JSONResponse({"error": {"message": "engine overloaded"}},
                                status_code=int(self.mode))
        branch = enum[0] if enum else "?"
        answer: dict[str, Any] = {
            "landmarks": [{"name": enum[-1] if enum else "?", "x": 224.0, "y": 112.0}],
            "branch": branch, "insertion_depth": 0.5, "description": "lumen ahead"}
        finish, refusal = "stop", None
        if self.mode == "unknown_branch":
            answer["branch"] = "RB42"
        elif self.mode == "depth":
            answer["insertion_depth"] = 1.6
        elif self.mode == "off_schema":
            answer = {"branch": branch, "depth": "half"}
        content: str | None = json.dumps(answer)
        if self.mode == "malformed":
            content = "Sure! The scope is in " + branch
        elif self.mode == "truncated":
            content, finish = (content or "")[:25], "length"
        elif self.mode == "refusal":
            content, refusal = None, "I can't assist with that."
        choice: dict[str, Any] = {"index": 0, "finish_reason": finish, "message": {
            "role": "assistant", "content": content, "refusal": refusal}}
        if req.logprobs and content:
            choice["logprobs"] = {"content": [{"token": c, "logprob": -0.01, "bytes": None,
                                               "top_logprobs": []} for c in content]}
        return JSONResponse({
            "id": f"chatcmpl-{len(self.requests)}", "object": "chat.completion",
            "created": int(time.time()), "model": req.model, "choices": [choice],
            "usage": {"prompt_tokens": 310, "completion_tokens": 45, "total_tokens": 355}})

    def _check(self, req: _ChatRequest) -> list[str]:
        """The problems a real engine would have with ``req``; returns the branch enum."""
        p = self.problems
        if req.model != MODEL:
            p.append(f"model {req.model!r} is not served")
        if req.temperature != 0:
            p.append("temperature is not 0")
        user = [m for m in req.messages if m.role == "user"]
        if len(user) != 1 or not isinstance(user[0].content, list):
            p.append("expected one user message with content parts")
            return []
        parts = user[0].content
        images = [x for x in parts if x.type == "image_url"]
        texts = [x.text or "" for x in parts if x.type == "text"]
        if len(images) != 1 or images[0].image_url is None or len(texts) != 1:
            p.append("expected one image_url part and one text part")
            return []
        m = DATA_URL.match(images[0].image_url.url)
        if m is None:
            p.append("image_url is not a base64 JPEG data URL")
        else:
            img = cv2.imdecode(np.frombuffer(base64.b64decode(m.group(1)), np.uint8),
                               cv2.IMREAD_COLOR)
            if img is None or img.shape != (448, 448, 3):
                p.append(f"image is not a 448x448 JPEG: {None if img is None else img.shape}")
        self.texts.append(texts[0])
        schema = req.response_format.json_schema.json_schema
        try:
            enum = list(schema["properties"]["branch"]["enum"])
            lm_enum = schema["properties"]["landmarks"]["items"]["properties"]["name"]["enum"]
        except (KeyError, TypeError):
            p.append("the schema has no branch / landmark name enum")
            return []
        if lm_enum != enum or not enum:
            p.append("landmark names and branch names differ")
        return enum


def _bound_socket() -> socket.socket:
    """A TCP socket bound to a free loopback port, not listening yet (connections to
    it are refused until ``listen``)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", 0))
    return s


@pytest.fixture()
def fake() -> Iterator[FakeOpenAI]:
    server = FakeOpenAI().start()
    try:
        yield server
    finally:
        server.stop()


def _backend(amap: AirwayMap, server_url: str, **options: Any) -> OpenAIBackend:
    b = make_backend("openai", amap, K, base_url=server_url, model=MODEL, **options)
    assert isinstance(b, OpenAIBackend)
    return b


FRAME = np.full((64, 64, 3), 110, np.uint8)


# ---- the backend against the fake server ------------------------------------------------
def test_a_well_formed_answer_becomes_a_proposal_in_frame_pixels(
        fake: FakeOpenAI, small_map: AirwayMap) -> None:
    b = _backend(small_map, fake.base_url)
    ctx = MotionContext(("Trachea", "RMB"))
    p = b.propose(FRAME, 12, ctx)
    assert fake.problems == []
    assert p.rejected is None and p.branch == "Trachea" and p.insertion_depth == 0.5
    # (224, 112) of 448 px -> (32, 16) of the 64 x 64 frame
    assert [(lm.name, lm.x, lm.y) for lm in p.landmarks] == [("LMB", 32.0, 16.0)]
    assert p.confidence == pytest.approx(np.exp(-0.01 * len("Trachea")))  # from logprobs
    assert ctx.text() in fake.texts[0]
    enum = fake.requests[0].response_format.json_schema.json_schema["properties"]["branch"]
    assert enum["enum"] == list(small_map.tree.names)
    b.propose(FRAME, 13, ctx)  # the connection is reused: one request each, no retries
    s = b.stats
    assert (s.requests, s.retries, s.answers) == (2, 0, 2)
    assert (s.prompt_tokens, s.completion_tokens) == (620, 90) and s.latency_count == 2


@pytest.mark.parametrize(("mode", "reason"), [
    ("malformed", "malformed_json"), ("off_schema", "off_schema"),
    ("unknown_branch", "unknown_branch"), ("truncated", "truncated"),
    ("refusal", "refused"), ("500", "http_500")])
def test_bad_answers_become_rejected_proposals(fake: FakeOpenAI, small_map: AirwayMap,
                                               mode: str, reason: str) -> None:
    fake.mode = mode
    p = _backend(small_map, fake.base_url).propose(FRAME, 4, None)
    assert fake.problems == []
    assert p.rejected == reason and p.branch is None and p.frame == 4
    assert len(fake.requests) == 1  # none of these is retried


def test_an_out_of_range_depth_is_clamped_and_flagged(fake: FakeOpenAI,
                                                      small_map: AirwayMap) -> None:
    fake.mode = "depth"
    b = _backend(small_map, fake.base_url)
    p = b.propose(FRAME, 0, None)
    assert p.rejected is None and p.insertion_depth == 1.0
    assert "insertion_depth 1.6 was outside [0, 1]" in p.description
    assert b.stats.depth_clamped == 1


def test_503_is_retried_a_bounded_number_of_times(fake: FakeOpenAI,
                                                  small_map: AirwayMap) -> None:
    fake.mode = "503"
    b = _backend(small_map, fake.base_url, max_retries=2, backoff_s=0.01)
    assert b.propose(FRAME, 0, None).rejected == "http_503"
    assert len(fake.requests) == 3 and b.stats.retries == 2


def test_a_slow_server_is_cut_at_the_deadline_and_not_retried(fake: FakeOpenAI,
                                                               small_map: AirwayMap) -> None:
    fake.delay_s = 10.0
    b = _backend(small_map, fake.base_url, timeout_s=0.5)
    t0 = time.perf_counter()
    p = b.propose(FRAME, 0, None)
    elapsed = time.perf_counter() - t0
    # cut at its 0.5 s, long before the answer (a bound that a loaded machine keeps)
    assert p.rejected == "timeout" and 0.4 < elapsed < 5.0
    assert len(fake.requests) == 1


def test_a_dead_server_costs_nothing_once_the_breaker_opens_and_is_used_again_after(
        small_map: AirwayMap, monkeypatch: pytest.MonkeyPatch) -> None:
    from breathvl.semantic.openai import backend as openai_backend

    sock = _bound_socket()  # bound, not listening: every connection is refused
    fake = FakeOpenAI(sock)
    b = _backend(small_map, fake.base_url, max_retries=1, backoff_s=0.01,
                 breaker_failures=3, breaker_cooldown_s=0.5)
    now = [100.0]  # the breaker's clock, moved by the test (not by a loaded machine)
    b.client.breaker.clock = lambda: now[0]
    encoded: list[int] = []
    encode = openai_backend.encode_frame

    def counted(*args: Any, **kwargs: Any) -> Any:
        encoded.append(1)
        return encode(*args, **kwargs)

    monkeypatch.setattr(openai_backend, "encode_frame", counted)
    try:
        for _ in range(3):
            assert b.propose(FRAME, 0, None).rejected == "connect_error"
        requests, encodes = b.stats.requests, len(encoded)
        for i in range(50):
            assert b.propose(FRAME, i, None).rejected == "circuit_open"
        # no request at all, and not even the image is encoded
        assert b.stats.requests == requests and len(encoded) == encodes
        fake.start()  # the server comes back; the breaker lets one probe through
        now[0] += 0.6  # past the cool-down
        p = b.propose(FRAME, 99, None)
        assert p.rejected is None and p.branch == "Trachea"
        assert not b.stats.circuit_open and fake.problems == []
    finally:
        fake.stop()


# ---- the vlm service, switched by configuration -------------------------------------------
def _store_with(redis_url: str, amap: AirwayMap) -> MapStore:
    """An emptied Redis holding ``amap`` as patient P9's map."""
    client = redis.Redis.from_url(redis_url)
    client.flushdb()
    store = MapStore(client)
    store.put("P9", amap, "blob")
    return store


@contextmanager
def _service(settings: VlmSettings, store: MapStore) -> Iterator[tuple[Any, str]]:
    """The vlm service with ``settings`` on a free loopback port: (a stub, its
    target); stopped afterwards."""
    servicer = SemanticServicer(settings, store)
    server = start_server("127.0.0.1", 0, lambda s: semantic_pb2_grpc.add_SemanticServicer_to_server(
        servicer, s), ["breathvl.v1.Semantic"])
    target = f"127.0.0.1:{server.port}"
    ch = channel(target)
    try:
        yield semantic_pb2_grpc.SemanticStub(ch), target
    finally:
        server.stop()
        ch.close()


def _frame_21_request() -> semantic_pb2.ProposeRequest:
    """Frame 21 (``FRAME``) of patient P9's map, after Trachea and RMB."""
    return semantic_pb2.ProposeRequest(
        map=common_pb2.MapRef(patient_id="P9"), camera=wire.intrinsics_to_proto(K),
        image=wire.encode_image(FRAME), frame=21, has_context=True,
        context=common_pb2.MotionContext(branches=["Trachea", "RMB"]))


def test_the_vlm_service_with_backend_openai_asks_the_configured_server(
        fake: FakeOpenAI, redis_url: str, small_map: AirwayMap) -> None:
    from prometheus_client import REGISTRY, generate_latest

    store = _store_with(redis_url, small_map)
    settings = VlmSettings(semantic_backend="openai", vlm_base_url=fake.base_url,
                           vlm_model=MODEL, vlm_api_key="sk-test-not-logged")
    assert "sk-test" not in repr(settings)
    with _service(settings, store) as (stub, _):
        req = _frame_21_request()
        res = stub.Propose(req, timeout=10)
        assert (res.backend, res.branch, res.frame, res.rejected) == ("openai", "Trachea", 21, "")
        assert fake.problems == [] and len(fake.requests) == 1
        assert MotionContext(("Trachea", "RMB")).text() in fake.texts[0]
        fake.mode = "unknown_branch"
        assert stub.Propose(req, timeout=10).rejected == "unknown_branch"
        metrics = generate_latest(REGISTRY).decode()
        assert 'breathvl_vlm_answers_total{service="vlm"}' in metrics
        assert 'breathvl_vlm_rejects_total{reason="unknown_branch",service="vlm"}' in metrics
        assert 'breathvl_vlm_tokens_total{kind="prompt",service="vlm"}' in metrics
        assert 'breathvl_vlm_request_seconds_count{service="vlm"}' in metrics
    # without a server configured: a clear refusal naming the variables
    with _service(VlmSettings(semantic_backend="openai"), store) as (stub, _):
        with pytest.raises(grpc.RpcError) as err:
            stub.Propose(req, timeout=10)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "BREATHVL_VLM_BASE_URL" in (err.value.details() or "")


def test_the_vlm_service_with_backend_atlas_openai_fuses_the_atlas_and_the_server(
        fake: FakeOpenAI, redis_url: str, small_map: AirwayMap) -> None:
    store = _store_with(redis_url, small_map)
    settings = VlmSettings(semantic_backend="atlas+openai", vlm_base_url=fake.base_url,
                           vlm_model=MODEL)
    with _service(settings, store) as (stub, _):
        req = _frame_21_request()
        # a flat frame: the atlas refuses it, the VLM's answer stands, saying so
        res = stub.Propose(req, timeout=60)
        assert (res.backend, res.frame, res.rejected) == ("atlas+openai", 21, "")
        assert res.description == "lumen ahead [vlm only: atlas flat_frame]"
        assert not res.has_branch_posterior
        # a textured one: the atlas's posterior, fused, and the VLM's words
        textured = np.random.default_rng(0).integers(0, 255, FRAME.shape, dtype=np.uint8)
        req.image.CopyFrom(wire.encode_image(textured))
        res = stub.Propose(req, timeout=60)
        assert (res.backend, res.rejected) == ("atlas+openai", "")
        assert fake.problems == [] and len(fake.requests) == 2
        assert res.has_branch_posterior and res.branch in res.branch_posterior
        assert res.description == "lumen ahead"
        d = stub.Describe(semantic_pb2.DescribeRequest(), timeout=10)
        assert (d.backend, d.model, d.model_server) == ("atlas+openai", MODEL, "ok")
        # the server down: the atlas's answer, saying so
        fake.mode = "unknown_branch"
        res = stub.Propose(req, timeout=60)
        assert res.rejected == "" and res.has_branch_posterior
        assert "atlas only: vlm unknown_branch" in res.description


def _describe(settings: VlmSettings, store: MapStore) -> tuple[Any, dict[str, str]]:
    """The vlm service's Describe answer and what the gateway's /readyz makes of it."""
    from services.gateway.readiness import describe_semantic

    with _service(settings, store) as (stub, target):
        res = stub.Describe(semantic_pb2.DescribeRequest(), timeout=10)
        return res, describe_semantic(target, timeout=5.0)


def test_describe_says_which_backend_and_model_answer_and_whether_the_server_lists_them(
        fake: FakeOpenAI, redis_url: str) -> None:
    store = MapStore(redis.Redis.from_url(redis_url))
    settings = VlmSettings(semantic_backend="openai",
                           vlm_base_url=fake.base_url.replace("://", "://user:pw@"),
                           vlm_model=MODEL)
    res, ready = _describe(settings, store)
    assert (res.backend, res.model, res.prompt, res.model_server) == (
        "openai", MODEL, "brea-vl-v1", "ok")
    assert res.base_url == fake.base_url.replace("://", "://***@")  # no credentials
    assert ready == {"backend": "openai", "model": MODEL, "base_url": res.base_url,
                     "prompt": "brea-vl-v1", "model_server": "ok"}
    fake.models = ["other-model"]
    res, _ = _describe(settings, store)
    assert res.model_server == (f"the server does not list model {MODEL!r} (it lists "
                                "other-model)")
    dead = VlmSettings(semantic_backend="openai", vlm_base_url="http://127.0.0.1:9/v1",
                       vlm_model=MODEL)
    assert _describe(dead, store)[0].model_server.startswith("unreachable: ")
    res, ready = _describe(VlmSettings(semantic_backend="openai"), store)
    assert "BREATHVL_VLM_BASE_URL" in res.model_server and res.model == ""
    res, ready = _describe(VlmSettings(semantic_backend="atlas"), store)
    assert ready == {"backend": "atlas"} and res.model_server == ""


def test_the_gateway_says_when_the_vlm_service_does_not_answer() -> None:
    from services.gateway.readiness import describe_semantic

    sock = _bound_socket()  # bound, never listening: nothing answers there
    try:
        got = describe_semantic(f"127.0.0.1:{sock.getsockname()[1]}", timeout=0.5)
    finally:
        sock.close()
    assert got == {"error": "no answer (UNAVAILABLE)"}


# ---- breathvl track --backend openai ------------------------------------------------------
@pytest.fixture(scope="module")
def case_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from breathvl.cli import main

    out = tmp_path_factory.mktemp("case") / "c11"
    assert main(["sim", "case", "--seed", "11", "--frames", "12", "--degradations", "none",
                 "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_breathvl_track_with_backend_openai_asks_the_server_for_every_frame(
        fake: FakeOpenAI, case_dir: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from breathvl.cli import main

    for var in ("BREATHVL_VLM_BASE_URL", "BREATHVL_VLM_MODEL"):
        monkeypatch.delenv(var, raising=False)
    out = tmp_path / "result"
    assert main(["track", "--case", str(case_dir), "--method", "semantic-only",
                 "--backend", "openai", "--base-url", fake.base_url, "--model", MODEL,
                 "--out", str(out)]) == 0
    assert fake.problems == [] and len(fake.requests) == 12
    assert "The scope" in fake.texts[0]  # the context sentence, known or not
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert len(records) == 12
    assert {r["proposal"]["backend"] for r in records} == {"openai"}
    assert {r["branch"] for r in records} == {"Trachea"}  # the fake's answer
    capsys.readouterr()
    # the model is required, and --base-url belongs to the openai backend
    assert main(["track", "--case", str(case_dir), "--backend", "openai", "--base-url",
                 fake.base_url, "--out", str(tmp_path / "x")]) == 2
    assert "BREATHVL_VLM_MODEL" in capsys.readouterr().err
    assert main(["track", "--case", str(case_dir), "--base-url", fake.base_url,
                 "--out", str(tmp_path / "y")]) == 2
    assert "--backend openai" in capsys.readouterr().err
