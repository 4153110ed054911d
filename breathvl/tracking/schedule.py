"""When the slow semantic loop runs and when its proposals reach the fast loop.

Two schedules with one interface (:class:`SemanticSchedule`):

- :class:`ReplaySchedule` (deterministic, for benchmarks): a proposal is requested
  on every ``every``-th frame and becomes available ``delay`` frames later, as if
  the backend needed ``delay`` frame intervals to answer. Defaults come from the
  paper's timings (BREA-VL answers in 240 ms): ``every = delay = ceil(0.240 · fps)``,
  i.e. 4 frames at 15 fps. The backend runs synchronously at request time or, with
  ``overlap`` (the gateway, whose backend is another process), in one worker thread
  while the next frames are tracked, its answer awaited on the frame it is due:
  the same proposals on the same frames, so the same poses.
- :class:`LiveSchedule` (a session with a real clock): the backend runs in its own
  thread on the latest frame submitted while it was idle; frames that arrive while
  it is busy are not queued (latest frame wins, nothing grows). It starts at most
  one request per ``min_interval_s`` (default the paper's 240 ms): a backend faster
  than the paper's (the embedded atlas answers in ~10 ms) must not re-initialize
  the registration on nearly every frame, which made tracking worse (seed-101, 450
  frames: 17.6 mm mean error with a proposal on 290 frames, against 7.0 mm in
  replay).

Either way a proposal is handed out once: the tracker uses it for the first frame
after it arrives.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from breathvl.semantic.backend import SemanticBackend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal

PAPER_SEMANTIC_LATENCY_S = 0.240


def frames_spanned(seconds: float, fps: float) -> int:
    """Frames ``seconds`` span at ``fps`` (at least 1)."""
    return max(1, math.ceil(seconds * fps - 1e-9))


def paper_frames(fps: float) -> int:
    """Frames the paper's semantic latency spans at ``fps`` (at least 1)."""
    return frames_spanned(PAPER_SEMANTIC_LATENCY_S, fps)


class SemanticSchedule(Protocol):
    def submit(self, frame: NDArray[np.uint8], index: int, context: MotionContext | None) -> bool:
        """Offer frame ``index`` to the semantic loop; True when it took the frame
        (replay: the backend ran on it during this call; live: the worker started
        on it), False when it ignored it."""
        ...

    def poll(self, index: int) -> SemanticProposal | None:
        """The newest proposal that has arrived by frame ``index`` and was not handed
        out yet, or None."""
        ...

    def pending(self) -> list[dict[str, Any]]:
        """The proposals that arrived or are due and were not handed out yet,
        JSON-ready (for a session checkpoint): ``{"arrival": frame index or None,
        "proposal": SemanticProposal.to_dict()}``. A request still running in a
        live schedule's worker is not in it."""
        ...

    def restore_pending(self, pending: list[dict[str, Any]]) -> None:
        """Take back what :meth:`pending` returned (KeyError/ValueError when
        malformed)."""
        ...

    def busy(self) -> bool:
        """Whether a request :meth:`pending` would wait for is still running (an
        overlapped replay schedule's; a live schedule's request in flight is never
        checkpointed, so it is never busy)."""
        ...

    def close(self) -> None: ...


@dataclass
class _Pending:
    arrival: int
    proposal: SemanticProposal | Future[SemanticProposal]


class ReplaySchedule:
    """Deterministic schedule: request every ``every`` frames, arrive ``delay`` later.

    With ``overlap`` and ``delay >= 1`` the backend runs in one worker thread (requests
    in order, one at a time), so that the frames until the answer is due are tracked
    meanwhile; the answer is awaited when it is due (:meth:`poll`) or checkpointed
    (:meth:`pending`). The proposals, and the frames they arrive on, are those of the
    synchronous schedule. A backend's exception is raised where it would have been
    handed out.
    """

    def __init__(self, backend: SemanticBackend, every: int, delay: int,
                 overlap: bool = False) -> None:
        if every < 1 or delay < 0:
            raise ValueError(f"need every >= 1 and delay >= 0, got every={every}, delay={delay}")
        self.backend = backend
        self.every = every
        self.delay = delay
        self._pending: list[_Pending] = []
        self.latencies_ms: list[float] = []
        self._worker = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="semantic-replay")
                        if overlap and delay >= 1 else None)

    def submit(self, frame: NDArray[np.uint8], index: int, context: MotionContext | None) -> bool:
        if index % self.every != 0:
            return False
        if self._worker is not None:
            future = self._worker.submit(self.backend.propose, np.array(frame, copy=True),
                                         index, context)
            self._pending.append(_Pending(index + self.delay, future))
            return True
        proposal = self.backend.propose(frame, index, context)
        self.latencies_ms.append(proposal.latency_ms)
        self._pending.append(_Pending(index + self.delay, proposal))
        return True

    def _resolve(self, p: _Pending) -> SemanticProposal:
        if isinstance(p.proposal, Future):
            p.proposal = p.proposal.result()
            self.latencies_ms.append(p.proposal.latency_ms)
        return p.proposal

    def poll(self, index: int) -> SemanticProposal | None:
        arrived = [p for p in self._pending if p.arrival <= index]
        if not arrived:
            return None
        self._pending = [p for p in self._pending if p.arrival > index]
        return [self._resolve(p) for p in arrived][-1]

    def pending(self) -> list[dict[str, Any]]:
        """As :meth:`SemanticSchedule.pending`; waits for a request still running
        (see :meth:`busy`)."""
        return [{"arrival": p.arrival, "proposal": self._resolve(p).to_dict()}
                for p in self._pending]

    def busy(self) -> bool:
        return any(isinstance(p.proposal, Future) and not p.proposal.done()
                   for p in self._pending)

    def restore_pending(self, pending: list[dict[str, Any]]) -> None:
        self._pending = [_Pending(int(p["arrival"]), SemanticProposal.from_dict(p["proposal"]))
                         for p in pending]

    def close(self) -> None:
        self._pending.clear()
        if self._worker is not None:
            self._worker.shutdown(wait=True, cancel_futures=True)


class LiveSchedule:
    """The backend in a worker thread; one frame in flight at most, latest wins, at
    most one request started per ``min_interval_s`` seconds (0 = as often as the
    backend is idle)."""

    def __init__(self, backend: SemanticBackend,
                 min_interval_s: float = PAPER_SEMANTIC_LATENCY_S) -> None:
        if min_interval_s < 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.backend = backend
        self.min_interval_s = float(min_interval_s)
        self._last_start = -math.inf
        self._lock = threading.Lock()
        self._busy = False
        self._ready: SemanticProposal | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        self.latencies_ms: list[float] = []
        self.skipped = 0
        self.throttled = 0

    def submit(self, frame: NDArray[np.uint8], index: int, context: MotionContext | None) -> bool:
        with self._lock:
            if self._closed:
                return False
            if self._busy:
                self.skipped += 1
                return False
            now = time.monotonic()
            if now - self._last_start < self.min_interval_s:
                self.throttled += 1
                return False
            self._last_start = now
            self._busy = True
        frame_copy = np.array(frame, copy=True)
        self._thread = threading.Thread(target=self._run, args=(frame_copy, index, context),
                                        name="semantic-loop", daemon=True)
        self._thread.start()
        return True

    def _run(self, frame: NDArray[np.uint8], index: int, context: MotionContext | None) -> None:
        try:
            proposal = self.backend.propose(frame, index, context)
        except Exception as e:  # a backend failure must not stop tracking
            proposal = SemanticProposal.rejection(f"backend error: {e}", frame=index,
                                                  latency_ms=0.0, backend=self.backend.name)
        with self._lock:
            self.latencies_ms.append(proposal.latency_ms)
            self._ready = proposal
            self._busy = False

    def poll(self, index: int) -> SemanticProposal | None:
        with self._lock:
            out, self._ready = self._ready, None
        return out

    def pending(self) -> list[dict[str, Any]]:
        with self._lock:
            ready = self._ready
        return [] if ready is None else [{"arrival": None, "proposal": ready.to_dict()}]

    def busy(self) -> bool:
        return False

    def restore_pending(self, pending: list[dict[str, Any]]) -> None:
        proposals = [SemanticProposal.from_dict(p["proposal"]) for p in pending]
        with self._lock:
            self._ready = proposals[-1] if proposals else None

    def close(self) -> None:
        with self._lock:
            self._closed = True
        if self._thread is not None:
            self._thread.join(timeout=10.0)
