"""A session opened before the vlm service has built its semantic backend (a map
uploaded a moment ago): a live session tracks on without proposals and says why; a
replay session's proposals wait for the backend (services.gateway.stages)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future

import numpy as np

from breathvl.geometry import Intrinsics
from breathvl_wire.v1 import common_pb2
from services.common.grpc_server import channel
from services.gateway.camera import SessionCamera
from services.gateway.stages import (
    REASON_SEMANTIC_UNAVAILABLE,
    REASON_WARMING_UP,
    RemoteSemanticBackend,
    SemanticUnavailable,
)

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
FRAME = np.full((64, 64, 3), 90, dtype=np.uint8)


def _backend(ready: Future[None], wait_ready: bool) -> RemoteSemanticBackend:
    # a vlm service that is not there: a call that is made fails at once
    return RemoteSemanticBackend(channel("127.0.0.1:1"), common_pb2.MapRef(patient_id="P1"),
                                 SessionCamera.of(K), timeout=2.0, ready=ready,  # type: ignore[arg-type]
                                 wait_ready=wait_ready)


def test_a_live_session_gets_no_proposal_while_its_backend_is_built_and_says_why() -> None:
    ready: Future[None] = Future()
    semantic = _backend(ready, wait_ready=False)
    t0 = time.monotonic()
    warming = semantic.propose(FRAME, 0, None)
    assert time.monotonic() - t0 < 2.0  # no call, no wait (a replay session waits here)
    assert isinstance(warming, SemanticUnavailable) and warming.rejected == REASON_WARMING_UP
    assert warming.branch is None
    assert semantic.available == (False, REASON_WARMING_UP)
    ready.set_result(None)
    called = semantic.propose(FRAME, 1, None)  # now the (absent) service is called
    assert isinstance(called, SemanticUnavailable)
    assert called.rejected.startswith(REASON_SEMANTIC_UNAVAILABLE + ": UNAVAILABLE")


def test_a_replay_sessions_proposal_waits_for_its_backend() -> None:
    ready: Future[None] = Future()
    semantic = _backend(ready, wait_ready=True)
    t0 = time.monotonic()  # before the timer starts: a late t0 would shorten the wait seen
    threading.Timer(0.4, ready.set_result, (None,)).start()
    p = semantic.propose(FRAME, 0, None)
    assert time.monotonic() - t0 >= 0.4
    assert p.rejected is not None and p.rejected != REASON_WARMING_UP  # it called the service
    assert p.rejected.startswith(REASON_SEMANTIC_UNAVAILABLE + ": UNAVAILABLE")


def test_without_a_prepare_call_nothing_waits() -> None:
    semantic = RemoteSemanticBackend(channel("127.0.0.1:1"), common_pb2.MapRef(patient_id="P1"),
                                     SessionCamera.of(K), timeout=2.0)
    p = semantic.propose(FRAME, 0, None)
    assert p.rejected is not None and p.rejected.startswith(REASON_SEMANTIC_UNAVAILABLE + ": UNAVAILABLE")
