"""When proposals reach the fast loop: replay (deterministic) and live (threaded)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking import schedule
from breathvl.tracking.schedule import LiveSchedule, ReplaySchedule, paper_frames

FRAME = np.zeros((4, 4, 3), dtype=np.uint8)


class FakeBackend:
    name = "fake"

    def __init__(self, wait: threading.Event | None = None) -> None:
        self.calls: list[tuple[int, MotionContext | None]] = []
        self.wait = wait

    def propose(self, frame: np.ndarray, frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        if self.wait is not None:
            self.wait.wait(5.0)
        self.calls.append((frame_index, context))
        return SemanticProposal(branch="RMB", insertion_depth=0.5, landmarks=(), description="",
                                confidence=0.9, frame=frame_index, latency_ms=1.0,
                                backend=self.name)


def test_paper_frames_is_240_ms_in_frames() -> None:
    assert paper_frames(15.0) == 4   # 3.6 frames
    assert paper_frames(25.0) == 6   # exactly 6.0
    assert paper_frames(1.0) == 1


def test_replay_requests_every_k_frames_and_delivers_d_frames_later_once() -> None:
    backend = FakeBackend()
    sched = ReplaySchedule(backend, every=4, delay=3)
    got = {}
    for i in range(12):
        p = sched.poll(i)
        if p is not None:
            got[i] = p.frame
        assert sched.submit(FRAME, i, MotionContext(("Trachea",))) == (i % 4 == 0)
    assert [c[0] for c in backend.calls] == [0, 4, 8]
    assert got == {3: 0, 7: 4, 11: 8}


def test_replay_hands_out_only_the_newest_of_several_arrivals() -> None:
    sched = ReplaySchedule(FakeBackend(), every=1, delay=2)
    for i in range(3):
        sched.submit(FRAME, i, None)
    p = sched.poll(10)
    assert p is not None and p.frame == 2
    assert sched.poll(11) is None


@pytest.mark.parametrize("overlap", [False, True])
def test_replay_with_overlap_hands_out_the_same_proposals_on_the_same_frames(
        overlap: bool) -> None:
    backend = FakeBackend()
    sched = ReplaySchedule(backend, every=2, delay=3, overlap=overlap)
    got = {}
    for i in range(14):
        p = sched.poll(i)
        if p is not None:
            got[i] = p.frame
        sched.submit(FRAME, i, MotionContext(("Trachea",)))
    assert got == {3: 0, 5: 2, 7: 4, 9: 6, 11: 8, 13: 10}
    assert [c[0] for c in backend.calls] == [0, 2, 4, 6, 8, 10, 12]
    # overlapped, the answer for frame 12 is never awaited: its latency is not known
    assert len(sched.latencies_ms) == (6 if overlap else 7)
    sched.close()


def test_replay_with_overlap_tracks_on_while_the_backend_answers() -> None:
    release = threading.Event()
    backend = FakeBackend(wait=release)
    sched = ReplaySchedule(backend, every=4, delay=2, overlap=True)
    assert sched.submit(FRAME, 0, None)
    assert sched.poll(1) is None  # not due yet: nothing waits for the backend
    assert backend.calls == []  # which has not answered (it waits for release)
    # checkpointing waits for the answer, then holds it
    threading.Timer(0.1, release.set).start()
    pending = sched.pending()
    assert [p["arrival"] for p in pending] == [2] and pending[0]["proposal"]["frame"] == 0
    p = sched.poll(2)
    assert p is not None and p.frame == 0
    sched.close()


def test_replay_with_overlap_raises_a_backend_error_when_the_answer_is_due() -> None:
    class Broken(FakeBackend):
        def propose(self, frame: np.ndarray, frame_index: int,
                    context: MotionContext | None) -> SemanticProposal:
            raise RuntimeError("backend down")

    sched = ReplaySchedule(Broken(), every=1, delay=1, overlap=True)
    sched.submit(FRAME, 0, None)
    with pytest.raises(RuntimeError, match="backend down"):
        sched.poll(1)
    sched.close()


def test_live_keeps_one_frame_in_flight_and_drops_the_rest() -> None:
    gate = threading.Event()
    backend = FakeBackend(wait=gate)
    sched = LiveSchedule(backend, min_interval_s=0.0)
    assert sched.submit(FRAME, 0, None)
    for i in range(1, 6):   # backend busy: not queued
        assert not sched.submit(FRAME, i, None)
    assert sched.skipped == 5
    assert sched.poll(6) is None
    gate.set()
    deadline = time.monotonic() + 5.0
    p = None
    while p is None and time.monotonic() < deadline:
        p = sched.poll(7)
        time.sleep(0.005)
    assert p is not None and p.frame == 0
    assert sched.poll(8) is None     # handed out once
    sched.submit(FRAME, 9, None)
    sched.close()
    assert [c[0] for c in backend.calls] == [0, 9]


def test_live_starts_at_most_one_request_per_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]  # the schedule's clock, moved by the test (not by a loaded machine)
    monkeypatch.setattr(schedule, "time", SimpleNamespace(monotonic=lambda: now[0]))
    backend = FakeBackend()
    sched = LiveSchedule(backend, min_interval_s=0.2)
    assert sched.submit(FRAME, 0, None)
    deadline = time.monotonic() + 5.0
    while sched.poll(1) is None and time.monotonic() < deadline:
        time.sleep(0.005)
    now[0] += 0.15
    assert not sched.submit(FRAME, 2, None)   # idle, but within 0.2 s of the last start
    assert sched.throttled == 1 and sched.skipped == 0
    now[0] += 0.1
    assert sched.submit(FRAME, 3, None)
    sched.close()
    assert [c[0] for c in backend.calls] == [0, 3]
    with pytest.raises(ValueError, match="min_interval_s"):
        LiveSchedule(backend, min_interval_s=-1.0)
