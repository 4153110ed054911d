"""What the ``Track`` stream's reader thread hands its tracking thread: typed events
in one queue, and the reader that makes them.

The reader takes the client's requests as they come, decodes each frame at once
(so that decoding and, for a method that registers, perception overlap the
tracking of the frames before it) and holds at most ``session.max_pending`` frames
received and not yet tracked: with ``backpressure`` ``drop`` a frame arriving when
they are all taken is dropped (:class:`FrameDropped`); with ``wait`` the reader
stops reading until a frame is tracked, and gRPC's flow control holds the
client's sends.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl_wire.v1 import tracking_pb2

Decoded = tuple[NDArray[np.uint8], int, float] | BadFrame
"""A received frame decoded (image, index, timestamp), or why it cannot be."""


class MalformedRequest:
    """A request message that does not parse as a ``TrackRequest``: the stream
    answers it (a ``FrameError``, or INVALID_ARGUMENT in place of the OpenSession)
    instead of gRPC ending the call with INTERNAL."""

    def __init__(self, size: int, reason: str) -> None:
        self.size = size
        self.reason = reason

    def __str__(self) -> str:
        return (f"a request of {self.size} bytes does not parse as a TrackRequest "
                f"({self.reason})")


Request = tracking_pb2.TrackRequest | MalformedRequest


@dataclass(frozen=True)
class FrameReceived:
    """A frame taken in: the message as sent, when it was received
    (``perf_counter``, s) and the frame decoded."""

    msg: tracking_pb2.Frame
    received: float
    decoded: Decoded


@dataclass(frozen=True)
class FrameDropped:
    """A frame dropped on arrival: ``max_pending`` frames were already waiting."""

    index: int


@dataclass(frozen=True)
class RequestRefused:
    """A request that is not a frame to track (malformed, a second OpenSession, an
    empty request): answered by a ``FrameError``."""

    frame: int
    code: str
    message: str


@dataclass(frozen=True)
class StreamEnded:
    """The request stream ended: the client half-closed it (``by_client``, a normal
    end) or went away."""

    by_client: bool


StreamEvent = FrameReceived | FrameDropped | RequestRefused | StreamEnded


class FrameReader:
    """The reader thread of one stream (see the module docstring).

    Args:
        requests: the stream's requests after the OpenSession.
        max_pending: frames received and not yet tracked, at most.
        wait: ``backpressure`` ``wait`` (else ``drop``).
        decode: a frame's decoding, on this thread.
        name: the thread's name.
    """

    def __init__(self, requests: Iterator[Request], max_pending: int, wait: bool,
                 decode: Callable[[tracking_pb2.Frame], Decoded], name: str) -> None:
        self.requests = requests
        self.wait = wait
        self.decode = decode
        self.events: queue.Queue[StreamEvent] = queue.Queue()
        self._slots = threading.Semaphore(max_pending)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._read, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def next(self, timeout: float) -> StreamEvent | None:
        """The next event, None when none came within ``timeout`` s."""
        try:
            return self.events.get(timeout=timeout)
        except queue.Empty:
            return None

    def taken(self) -> None:
        """A received frame's tracking starts: its slot is free again."""
        self._slots.release()

    def close(self) -> None:
        """Stop waiting for slots (the stream is ending)."""
        self._closing.set()

    def _take_slot(self) -> bool | None:
        """A slot for a received frame: True, False (drop it) or None (closing)."""
        if not self.wait:
            return self._slots.acquire(blocking=False)
        while not self._slots.acquire(timeout=0.5):
            if self._closing.is_set():
                return None
        return True

    def _read(self) -> None:
        by_client = False
        try:
            for req in self.requests:
                event = self._event(req)
                if event is None:
                    return
                self.events.put(event)
            by_client = True
        except Exception:  # the client went away; the tracking thread ends the stream
            pass
        finally:
            self.events.put(StreamEnded(by_client))

    def _event(self, req: Request) -> StreamEvent | None:
        if isinstance(req, MalformedRequest):
            return RequestRefused(0, "BAD_FRAME", str(req))
        kind = req.WhichOneof("request")
        if kind != "frame":
            return RequestRefused(0, "BAD_REQUEST",
                                  "OpenSession may be sent once, as the first request"
                                  if kind == "open" else
                                  "a TrackRequest with neither open nor frame set")
        taken = self._take_slot()
        if taken is None:
            return None
        if not taken:
            return FrameDropped(req.frame.index)
        received = time.perf_counter()
        return FrameReceived(req.frame, received, self.decode(req.frame))
