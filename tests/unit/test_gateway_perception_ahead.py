"""services.gateway.stages.PerceptionAhead: a frame's perception started when the
frame is received gives the same result as perceiving it when its turn comes."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from breathvl.errors import StageUnavailable
from breathvl.perception.base import DepthResponse
from breathvl.perception.stage import Percept
from services.gateway.stages import PerceptionAhead


class FakeRemote:
    """Perceives a frame as its mean value; records the order of the calls."""

    backend = "fake"

    def __init__(self, gate: threading.Event | None = None, fail: bool = False) -> None:
        self.calls: list[float] = []
        self.gate = gate
        self.fail = fail

    def perceive(self, frame: np.ndarray) -> Percept:
        if self.gate is not None:
            self.gate.wait(5.0)
        self.calls.append(float(frame.mean()))
        if self.fail:
            raise StageUnavailable("perception", "UNAVAILABLE: down")
        return Percept(depth=np.full((2, 2), frame.mean(), dtype=np.float32),
                       response=DepthResponse(1.0, 0.0, 1.0), lumens=(), landmarks=())


def frame(v: int) -> np.ndarray:
    return np.full((4, 4, 3), v, dtype=np.uint8)


def test_frames_perceived_ahead_give_their_own_results_in_order() -> None:
    remote = FakeRemote()
    ahead = PerceptionAhead(remote, limit=4)  # type: ignore[arg-type]
    frames = [frame(v) for v in (10, 20, 30)]
    for f in frames:
        ahead.ahead(f)
    got = [float(ahead.perceive(f).depth[0, 0]) for f in frames]
    assert got == [10.0, 20.0, 30.0]
    assert remote.calls == [10.0, 20.0, 30.0]  # once each, in the order received
    ahead.close()


def test_a_frame_not_handed_ahead_is_perceived_at_once() -> None:
    remote = FakeRemote()
    ahead = PerceptionAhead(remote, limit=2)  # type: ignore[arg-type]
    other = frame(7)
    ahead.ahead(frame(7))  # an equal array, not the same one
    assert float(ahead.perceive(other).depth[0, 0]) == 7.0
    assert len(remote.calls) == 2
    ahead.close()


def test_the_call_runs_while_the_caller_does_other_work() -> None:
    gate = threading.Event()
    remote = FakeRemote(gate=gate)
    ahead = PerceptionAhead(remote, limit=2)  # type: ignore[arg-type]
    f = frame(5)
    ahead.ahead(f)
    assert remote.calls == []  # ahead() does not wait for the call (it waits for the gate)
    gate.set()
    assert float(ahead.perceive(f).depth[0, 0]) == 5.0
    ahead.close()


def test_more_frames_than_the_limit_forget_the_oldest() -> None:
    gate = threading.Event()
    remote = FakeRemote(gate=gate)
    ahead = PerceptionAhead(remote, limit=2)  # type: ignore[arg-type]
    frames = [frame(v) for v in (1, 2, 3)]
    for f in frames:
        ahead.ahead(f)
    gate.set()
    assert [float(ahead.perceive(f).depth[0, 0]) for f in frames] == [1.0, 2.0, 3.0]
    ahead.close()


def test_a_stage_failure_is_raised_for_its_frame() -> None:
    ahead = PerceptionAhead(FakeRemote(fail=True), limit=2)  # type: ignore[arg-type]
    f = frame(3)
    ahead.ahead(f)
    with pytest.raises(StageUnavailable, match="down"):
        ahead.perceive(f)
    ahead.close()
