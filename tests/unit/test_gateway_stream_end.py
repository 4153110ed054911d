"""How a ``Track`` stream's end decides its session's checkpoint
(services/gateway/track.py, :class:`services.gateway.pipeline.StreamEnd`).

The servicer's generator is driven here as gRPC drives it: it takes responses one
by one, and after a response that went out on a cancelled call it takes no more and
closes the generator. The session and the checkpoint store are fakes that record
what the gateway does to them; nothing is tracked (the client sends no frame).
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass, field

import pytest

from breathvl_wire.v1 import tracking_pb2
from services.gateway.track import TrackerServicer


@dataclass
class _Method:
    name: str = "navigator"


@dataclass
class _Session:
    """What the servicer reads and calls of a session that tracked no frame."""

    id: str = "f" * 32
    lease: str = "lease-1"
    patient_id: str = "p1"
    version: str = "v1"
    schedule: str = "replay"
    resumed: bool = False
    recording_state: None = None
    recording: None = None
    opened_with: bytes = tracking_pb2.OpenSession(patient_id="p1").SerializeToString()
    max_pending: int = 4
    backpressure: str = "wait"
    frames_tracked: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    proposals: int = 0
    last_index: int | None = None
    method: _Method = field(default_factory=_Method)
    closed: bool = False

    def status(self, state: str, message: str = "") -> tracking_pb2.SessionStatus:
        return tracking_pb2.SessionStatus(session_id=self.id, state=state, message=message)

    def checkpoint(self) -> bytes:
        return b"{}"

    def close(self) -> None:
        self.closed = True


class _Store:
    """A checkpoint store that records its calls."""

    ttl_s = 900

    def __init__(self) -> None:
        self.calls: list[str] = []

    def save(self, session_id: str, lease: str, data: bytes) -> bool:
        self.calls.append("save")
        return True

    def delete(self, session_id: str, lease: str) -> bool:
        self.calls.append("delete")
        return True


class _Context:
    """A servicer context whose call stays active (as gRPC reports a cancelled call
    for a while after its request iterator has ended)."""

    def __init__(self) -> None:
        self.active = True

    def is_active(self) -> bool:
        return self.active

    def abort(self, code: object, details: str) -> None:
        raise AssertionError(f"aborted: {code} {details}")


@pytest.fixture
def servicer(monkeypatch: pytest.MonkeyPatch) -> tuple[TrackerServicer, _Store, _Session]:
    store, session = _Store(), _Session()
    s = TrackerServicer(downstream=None, max_sessions=1,  # type: ignore[arg-type]
                        checkpoints=store)  # type: ignore[arg-type]
    monkeypatch.setattr(s, "_open", lambda requests, context: session)
    return s, store, session


def _requests() -> Iterator[tracking_pb2.TrackRequest]:
    """The stream after its OpenSession: it ends without an error (a half-close,
    or a cancellation that gRPC reports as one)."""
    return iter(())


def _states(responses: list[tracking_pb2.TrackResponse]) -> list[str]:
    return [r.status.state for r in responses]


def test_a_half_close_whose_closed_status_goes_out_forgets_the_checkpoint(
        servicer: tuple[TrackerServicer, _Store, _Session]) -> None:
    s, store, session = servicer
    responses = list(s.Track(_requests(), _Context()))  # type: ignore[arg-type]
    assert _states(responses) == ["ready", "closed"]
    assert store.calls == ["save", "delete"]  # the open checkpoint, then forgotten
    assert session.closed


def test_a_cancelled_call_that_looked_half_closed_keeps_the_checkpoint(
        servicer: tuple[TrackerServicer, _Store, _Session]) -> None:
    s, store, session = servicer
    context = _Context()
    gen = s.Track(_requests(), context)  # type: ignore[arg-type]
    assert isinstance(gen, Generator)
    responses = [next(gen), next(gen)]
    assert _states(responses) == ["ready", "closed"]
    # the closed status went out on a cancelled call: gRPC takes nothing more
    context.active = False
    gen.close()
    assert store.calls == ["save", "save"]  # the open checkpoint, then the end's
    assert session.closed


def test_a_client_that_went_away_keeps_the_checkpoint(
        servicer: tuple[TrackerServicer, _Store, _Session]) -> None:
    s, store, _ = servicer

    def gone() -> Iterator[tracking_pb2.TrackRequest]:
        raise RuntimeError("the client went away")
        yield  # pragma: no cover

    responses = list(s.Track(gone(), _Context()))  # type: ignore[arg-type]
    assert _states(responses) == ["ready", "closed"]
    assert store.calls == ["save", "save"]
