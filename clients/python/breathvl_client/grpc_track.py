"""Streaming a video through the gateway's ``Track`` stream.

The client opens the session (``OpenSession``: patient id, camera, fps, method,
options), waits for the gateway's first ``SessionStatus`` (the session is ready:
map loaded), then sends one ``Frame`` per video frame, index ``k`` and timestamp
``k / fps`` s (as ``breathvl track`` numbers them), and half-closes after the last.

Pacing, on a monotonic clock:

* default: frame ``k`` leaves at ``t0 + k / fps`` (the video's own rate, as a scope
  would deliver it; ``t0`` is when the session became ready). A client that falls
  behind sends at once and does not skip frames; a gateway that falls behind drops
  frames (``FrameError`` ``FRAME_DROPPED``), which are counted.
* ``fast``: as fast as the gateway answers, with at most ``max_pending_frames``
  frames sent and not yet answered (by a pose or a frame error). The session asks
  the gateway for the same bound and for ``backpressure: "wait"`` (it stops reading
  the stream rather than drop a frame), so that every frame is tracked: with the
  ``replay`` semantic schedule the poses are those of ``breathvl track``. Paced
  streams ask for ``"drop"`` (live video: a late frame is worth less than the
  next).

Requests are produced on gRPC's request thread (reading, encoding, pacing); answers
are read on the caller's thread and handed to a :class:`TrackCollector`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

import grpc
import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import Intrinsics
from breathvl.tracking.start import StartHint
from breathvl.v1 import tracking_pb2, tracking_pb2_grpc
from breathvl.wire import encode_image, intrinsics_to_proto, start_to_proto
from breathvl_client.errors import ClientError, TrackStreamError
from breathvl_client.results import TrackCollector

SCHEDULES = ("live", "replay")


@dataclass(frozen=True)
class TrackConfig:
    """One Track session.

    Attributes:
        patient_id: whose airway map (``^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$``).
        camera: the scope's intrinsics; width and height are the frames' size (px).
        fps: the video's frame rate (frames/s, > 0); also sets the timestamps.
        method: tracking method name (``navigator``, the default; ``breath-vl``,
            ``fam``, ...).
        map_version: the map version (0 = the latest).
        schedule: the semantic schedule, ``live`` or ``replay``.
        image_format: ``jpeg``, ``png`` or ``raw``; ``jpeg_quality`` 0-100.
        fast: send as fast as the gateway answers instead of at ``fps``.
        max_pending_frames: with ``fast``, frames in flight at most; also sent as the
            session's back-pressure bound.
        open_timeout_s: how long to wait for the session to become ready (s).
        start_branch, start_depth: where the scope is at the first frame, when the
            caller knows it: a branch of the map and the insertion depth along it
            (in [0, 1]); None = the method finds it (``OpenSession.start`` unset).
    """

    patient_id: str
    camera: Intrinsics
    fps: float
    method: str = "navigator"
    map_version: int = 0
    schedule: str = "live"
    image_format: str = "jpeg"
    jpeg_quality: int = 95
    fast: bool = False
    max_pending_frames: int = 4
    open_timeout_s: float = 120.0
    start_branch: str | None = None
    start_depth: float = 0.0

    def __post_init__(self) -> None:
        if not self.fps > 0:
            raise ClientError(f"the video's frame rate must be positive, got {self.fps}")
        if self.start_branch is not None and not self.start_branch:
            raise ClientError("the start branch name is empty")
        if not 0.0 <= self.start_depth <= 1.0:
            raise ClientError(f"the start insertion depth must be in [0, 1], "
                              f"got {self.start_depth}")
        if self.schedule not in SCHEDULES:
            raise ClientError(f"unknown schedule {self.schedule!r}: live or replay")
        if self.max_pending_frames < 1:
            raise ClientError("max_pending_frames must be at least 1")


class Progress(Protocol):
    """What the stream reports as it goes (a progress bar, or nothing)."""

    def answered(self, collector: TrackCollector) -> None:
        """A frame was answered (pose or frame error)."""

    def warn(self, message: str) -> None:
        """Something the user should see, e.g. a frame error."""


class NoProgress:
    def answered(self, collector: TrackCollector) -> None:
        pass

    def warn(self, message: str) -> None:
        pass


def open_request(cfg: TrackConfig) -> tracking_pb2.TrackRequest:
    """The first request of the stream (with ``start`` when the config names a
    start branch)."""
    start = None if cfg.start_branch is None else start_to_proto(
        StartHint(branch=cfg.start_branch, insertion_depth=cfg.start_depth))
    return tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=cfg.patient_id, map_version=cfg.map_version,
        camera=intrinsics_to_proto(cfg.camera), fps=cfg.fps, method=cfg.method,
        options=tracking_pb2.SessionOptions(semantic_schedule=cfg.schedule,
                                            max_pending_frames=cfg.max_pending_frames,
                                            backpressure="wait" if cfg.fast else "drop"),
        start=start))


@dataclass
class TrackOutcome:
    """What a finished stream left: the collected answers and the counts.

    Attributes:
        collector: every answer (poses, proposals, statuses, frame errors).
        frames_sent: frames the client sent.
        wall_s: s from the first frame sent (or the session's readiness) to the end.
        error: the stream's final gRPC error, None when it ended cleanly.
    """

    collector: TrackCollector
    frames_sent: int
    wall_s: float
    error: TrackStreamError | None = None


class TrackStream:
    """One run of the Track stream over ``frames`` ((H, W, 3) uint8 RGB, in order).

    ``clock`` (monotonic, s) is injectable for the tests.
    """

    def __init__(self, channel: grpc.Channel, cfg: TrackConfig,
                 frames: Iterable[NDArray[np.uint8]], metadata: list[tuple[str, str]],
                 progress: Progress | None = None, target: str = "",
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._stub = tracking_pb2_grpc.TrackerStub(channel)
        self.cfg = cfg
        self._frames = frames
        self._metadata = metadata
        self._progress: Progress = progress or NoProgress()
        self._target = target
        self._clock = clock
        self.collector = TrackCollector()
        self._lock = threading.Condition()
        self._outstanding: dict[int, float] = {}  # frame index -> send time
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._call: grpc.Future | None = None
        self._request_error: BaseException | None = None
        self.frames_sent = 0
        self.t_start: float | None = None
        self._semantic_available: bool | None = None
        self._drops_warned = 0

    # -- requests (gRPC's request thread) -----------------------------------------
    def _requests(self) -> Iterator[tracking_pb2.TrackRequest]:
        yield open_request(self.cfg)
        if not self._ready.wait(self.cfg.open_timeout_s):
            self._fail(ClientError(f"the gateway did not confirm the session within "
                                   f"{self.cfg.open_timeout_s:.0f} s"))
            return
        if self._stop.is_set():
            return
        cfg = self.cfg
        t0 = self._clock()
        self.t_start = t0
        try:
            for k, frame in enumerate(self._frames):
                if not self._wait_turn(k, t0):
                    return
                image = encode_image(frame, cfg.image_format, cfg.jpeg_quality)
                req = tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
                    image=image, index=k, timestamp=k / cfg.fps))
                with self._lock:
                    self._outstanding[k] = self._clock()
                    self.frames_sent += 1
                yield req
        except Exception as e:  # reading or encoding the video: report it, not gRPC's
            self._fail(e)

    def _wait_turn(self, k: int, t0: float) -> bool:
        """Block until frame ``k`` may leave; False when the stream is over."""
        if self.cfg.fast:
            with self._lock:
                while len(self._outstanding) >= self.cfg.max_pending_frames:
                    if self._stop.is_set():
                        return False
                    self._lock.wait(0.5)
        else:
            delay = t0 + k / self.cfg.fps - self._clock()
            if delay > 0:
                self._stop.wait(delay)
        return not self._stop.is_set()

    def _fail(self, error: BaseException) -> None:
        self._request_error = error
        self._stop.set()
        if self._call is not None:
            self._call.cancel()

    # -- answers (the caller's thread) --------------------------------------------
    def run(self) -> TrackOutcome:
        """Stream every frame; returns when the gateway ends the stream.

        Raises the error that stopped the requests (an unreadable video, a session
        that never became ready); a gRPC error status is returned in the outcome
        (with what was tracked until then).
        """
        call = self._stub.Track(self._requests(), metadata=self._metadata)
        self._call = call
        error: TrackStreamError | None = None
        t_end = self._clock()
        try:
            for response in call:
                self._on_response(response)
        except grpc.RpcError as e:
            if self._request_error is None:
                code = e.code().name if e.code() is not None else "UNKNOWN"
                error = TrackStreamError(code, e.details() or "", self._target)
        except BaseException:
            call.cancel()
            raise
        finally:
            t_end = self._clock()
            self._stop.set()
            self._ready.set()
            with self._lock:
                self._lock.notify_all()
        if self._request_error is not None:
            raise self._request_error
        t0 = self.t_start if self.t_start is not None else t_end
        return TrackOutcome(self.collector, self.frames_sent, max(t_end - t0, 0.0), error)

    def _on_response(self, response: tracking_pb2.TrackResponse) -> None:
        kind = response.WhichOneof("response")
        now = self._clock()
        frame = -1
        if kind == "pose":
            frame = int(response.pose.frame)
        elif kind == "error":
            frame = int(response.error.frame)
        with self._lock:
            sent_at = self._outstanding.pop(frame, None) if frame >= 0 else None
            self._lock.notify_all()
        self.collector.add(response, now, sent_at,
                           frame / self.cfg.fps if frame >= 0 else None)
        if kind == "status":
            self._on_status(response.status)
            self._ready.set()
        elif kind == "error":
            self._on_frame_error(response.error)
        if kind in ("pose", "error"):
            self._progress.answered(self.collector)

    def _on_status(self, s: tracking_pb2.SessionStatus) -> None:
        was = self._semantic_available
        self._semantic_available = bool(s.semantic_available)
        if was is not None and was != s.semantic_available:
            state = "back" if s.semantic_available else "unavailable"
            msg = f": {s.message}" if s.message else ""
            self._progress.warn(f"warning: semantic proposals {state}{msg}")
        elif was is None and not s.semantic_available and s.message:
            self._progress.warn(f"warning: {s.message}")

    def _on_frame_error(self, e: tracking_pb2.FrameError) -> None:
        if e.code == "FRAME_DROPPED":
            self._drops_warned += 1
            if self._drops_warned > 5:
                if self._drops_warned == 6:
                    self._progress.warn("warning: further dropped frames are counted in "
                                        "track.json, not printed")
                return
        self._progress.warn(f"warning: frame {e.frame}: {e.code}: {e.message}")
