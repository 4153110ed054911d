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
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

import grpc
import numpy as np
from numpy.typing import NDArray

from breathvl_client.errors import ClientError, TrackStreamError
from breathvl_client.results import TrackCollector
from breathvl_client.video import encode_image
from breathvl_wire.camera import CameraLike, camera_to_proto
from breathvl_wire.tracking import branch_start_to_proto
from breathvl_wire.v1 import common_pb2, tracking_pb2, tracking_pb2_grpc

SCHEDULES = ("live", "replay")
RESUMABLE_CODES = frozenset({"UNAVAILABLE"})
"""gRPC codes after which the session is resumed: the gateway went away or is
draining (a refused resume, NOT_FOUND or FAILED_PRECONDITION, is final)."""


@dataclass(frozen=True)
class TrackConfig:
    """One Track session.

    Attributes:
        patient_id: whose airway map (``^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$``).
        camera: the scope's intrinsics (anything with ``fx``, ``fy``, ``cx``, ``cy``,
            ``width``, ``height``, ``distortion``: a
            :class:`breathvl_wire.camera.Camera`); width and height are the frames'
            size (px), with ``optics.crop`` the crop's.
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
        resume: resume the session when the stream breaks (see :class:`TrackStream`).
        resume_timeout_s: give up resuming after this long without success (s).
        resume_buffer: the last frames kept (encoded) to send again after a resume.
        record: ask the gateway to record the session (``options.record``).
        optics: a real scope's optics as sent in ``OpenSession.optics``
            (camera.json's ``optics`` block, :func:`breathvl_client.scope.read_scope`);
            the frames go as recorded (the gateway crops them).
        open_session: the ``OpenSession`` to send as it is instead of one built from
            these fields (a replay sends the recorded one); the fields above still
            pace the stream.
    """

    patient_id: str
    camera: CameraLike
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
    resume: bool = True
    resume_timeout_s: float = 60.0
    resume_buffer: int = 256
    record: bool = False
    optics: common_pb2.ScopeOptics | None = None
    open_session: tracking_pb2.OpenSession | None = None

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
        if self.resume_timeout_s < 0:
            raise ClientError("the resume timeout must not be negative")
        if self.resume_buffer < self.max_pending_frames:
            raise ClientError("the resume buffer must hold at least max_pending_frames frames")


class Progress(Protocol):
    """What the stream reports as it goes (a progress bar, or nothing)."""

    def answered(self, collector: TrackCollector) -> None:
        """A frame was answered (pose or frame error)."""

    def warn(self, message: str) -> None:
        """Something the user should see, e.g. a frame error."""


class PoseListener(Protocol):
    """Gets the session's statuses and its poses as they arrive (on the answers'
    thread; e.g. :class:`breathvl_client.igtl.IgtlPoses`). An exception raised here
    ends the stream and is raised by :meth:`TrackStream.run`."""

    def status(self, s: tracking_pb2.SessionStatus) -> None: ...

    def pose(self, p: tracking_pb2.PoseUpdate) -> None: ...


class NoProgress:
    def answered(self, collector: TrackCollector) -> None:
        pass

    def warn(self, message: str) -> None:
        pass


def open_request(cfg: TrackConfig, resume_session_id: str | None = None
                 ) -> tracking_pb2.TrackRequest:
    """The first request of the stream (with ``start`` when the config names a
    start branch; the same with ``resume_session_id`` to resume a session)."""
    if cfg.open_session is not None:
        msg = tracking_pb2.OpenSession()
        msg.CopyFrom(cfg.open_session)
        msg.resume_session_id = resume_session_id or ""
        return tracking_pb2.TrackRequest(open=msg)
    start = None if cfg.start_branch is None else branch_start_to_proto(
        cfg.start_branch, cfg.start_depth)
    return tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=cfg.patient_id, map_version=cfg.map_version,
        camera=camera_to_proto(cfg.camera), fps=cfg.fps, method=cfg.method,
        options=tracking_pb2.SessionOptions(semantic_schedule=cfg.schedule,
                                            max_pending_frames=cfg.max_pending_frames,
                                            backpressure="wait" if cfg.fast else "drop",
                                            record=cfg.record),
        start=start, resume_session_id=resume_session_id or "", optics=cfg.optics))


@dataclass
class TrackOutcome:
    """What a finished stream left: the collected answers and the counts.

    Attributes:
        collector: every answer (poses, proposals, statuses, frame errors).
        frames_sent: frames the client sent.
        wall_s: s from the first frame sent (or the session's readiness) to the end.
        error: the stream's final gRPC error, None when it ended cleanly.
        reconnects: resume attempts after the stream broke.
        frames_retracked: frames answered before a break and sent again after the
            resume (their first answers forgotten).
        frames_lost: frames sent that got no answer (no longer in the resume
            buffer, or the stream ended with an error before their answer).
        first_pose_s: s from the open request to the first pose (the session's
            start-up: the map, the per-map caches), None without a pose.
    """

    collector: TrackCollector
    frames_sent: int
    wall_s: float
    error: TrackStreamError | None = None
    reconnects: int = 0
    frames_retracked: int = 0
    frames_lost: int = 0
    first_pose_s: float | None = None


class TrackStream:
    """One run of the Track stream over ``frames`` ((H, W, 3) uint8 RGB, in order;
    or ``Frame`` messages, sent as they are: a recording's, with their own index
    and timestamp).

    When the stream breaks (``UNAVAILABLE``: the gateway restarted, went away, or
    is draining) after the session opened, and ``cfg.resume`` is on, the stream is
    opened again with ``resume_session_id`` (backoff 0.5 s doubling to 8 s, for up
    to ``cfg.resume_timeout_s`` s; on the same target: behind a load balancer that
    is another gateway replica). The gateway answers the last frame its checkpoint
    covers; the frames sent after it are sent again from a buffer of the last
    ``cfg.resume_buffer`` frames, their earlier answers are forgotten (counted in
    ``frames_retracked``), and a frame no longer in the buffer is counted in
    ``frames_lost``. A resume the gateway refuses (``NOT_FOUND``: the checkpoint
    expired; ``FAILED_PRECONDITION``: the map version is gone) ends the stream
    with that error.

    ``clock`` (monotonic, s) and ``sleep`` are injectable for the tests.
    """

    def __init__(self, channel: grpc.Channel, cfg: TrackConfig,
                 frames: Iterable[NDArray[np.uint8] | tracking_pb2.Frame],
                 metadata: list[tuple[str, str]],
                 progress: Progress | None = None, target: str = "",
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 listener: PoseListener | None = None) -> None:
        self._stub = tracking_pb2_grpc.TrackerStub(channel)
        self.cfg = cfg
        self._frames = iter(frames)
        self._metadata = metadata
        self._progress: Progress = progress or NoProgress()
        self._target = target
        self._clock = clock
        self._sleep = sleep
        self.collector = TrackCollector()
        self._listener = listener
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
        # resume: the session, the frames sent lately, what the next call sends first
        self.session_id: str | None = None
        self.recording_id: str | None = None  # SessionStatus.recording_id (record)
        self._attempt = 0
        self._opened_at: float | None = None  # the first call's open request
        self._next_index = 0  # the next frame taken from the video
        self._sent: OrderedDict[int, tracking_pb2.TrackRequest] = OrderedDict()
        self._resend: deque[tracking_pb2.TrackRequest] = deque()
        self._video_done = False
        self.reconnects = 0
        self.frames_retracked = 0
        self.frames_lost = 0
        self._last_resumed: float | None = None

    # -- requests (gRPC's request thread) -----------------------------------------
    def _requests(self, attempt: int, resume_id: str | None
                  ) -> Iterator[tracking_pb2.TrackRequest]:
        yield open_request(self.cfg, resume_id)
        ready = self._ready
        if not ready.wait(self.cfg.open_timeout_s):
            if attempt == self._attempt:
                self._fail(ClientError(f"the gateway did not confirm the session within "
                                       f"{self.cfg.open_timeout_s:.0f} s"))
            return
        if self._stop.is_set() or attempt != self._attempt:
            return
        cfg = self.cfg
        if self.t_start is None:
            self.t_start = self._clock()
        t0 = self.t_start
        try:
            while True:
                with self._lock:
                    if attempt != self._attempt:
                        return
                    k = int(self._resend[0].frame.index) if self._resend else self._next_index
                if not self._wait_turn(k, t0, attempt):
                    return
                with self._lock:
                    if attempt != self._attempt:
                        return
                    if self._resend:
                        req = self._resend.popleft()
                    else:
                        item = next(self._frames, None)
                        if item is None:
                            self._video_done = True
                            return
                        if isinstance(item, tracking_pb2.Frame):  # as recorded: sent as is
                            k = int(item.index)
                            req = tracking_pb2.TrackRequest(frame=item)
                        else:
                            image = encode_image(item, cfg.image_format, cfg.jpeg_quality)
                            req = tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
                                image=image, index=k, timestamp=k / cfg.fps))
                        self._next_index = k + 1
                        self.frames_sent += 1
                        self._sent[k] = req
                        while len(self._sent) > cfg.resume_buffer:
                            self._sent.popitem(last=False)
                    self._outstanding[int(req.frame.index)] = self._clock()
                yield req
        except Exception as e:  # reading or encoding the video: report it, not gRPC's
            self._fail(e)

    def _wait_turn(self, k: int, t0: float, attempt: int) -> bool:
        """Block until frame ``k`` may leave; False when the stream (or this attempt)
        is over."""
        if self.cfg.fast:
            with self._lock:
                while len(self._outstanding) >= self.cfg.max_pending_frames:
                    if self._stop.is_set() or attempt != self._attempt:
                        return False
                    self._lock.wait(0.5)
        else:
            delay = t0 + k / self.cfg.fps - self._clock()
            if delay > 0:
                self._stop.wait(delay)
        return not self._stop.is_set() and attempt == self._attempt

    def _fail(self, error: BaseException) -> None:
        self._request_error = error
        self._stop.set()
        if self._call is not None:
            self._call.cancel()

    # -- answers (the caller's thread) --------------------------------------------
    def run(self) -> TrackOutcome:
        """Stream every frame; returns when the gateway ends the stream (resuming
        the session after a broken stream, see the class docstring).

        Raises the error that stopped the requests (an unreadable video, a session
        that never became ready); a gRPC error status is returned in the outcome
        (with what was tracked until then).
        """
        error: TrackStreamError | None = None
        t_end = self._clock()
        resume_id: str | None = None
        broken_at: float | None = None
        tries = 0
        try:
            while True:
                error = self._run_call(resume_id)
                if error is None or self._request_error is not None or \
                        not self._resumable(error):
                    break
                now = self._clock()
                if broken_at is None or (self._last_resumed is not None
                                         and self._last_resumed >= broken_at):
                    broken_at, tries = now, 0  # a new break (the last one was resumed)
                    self._progress.warn(f"warning: the Track stream broke ({error.code}: "
                                        f"{error.details}); resuming session "
                                        f"{self.session_id}")
                waited = now - broken_at
                if waited >= self.cfg.resume_timeout_s:
                    self._progress.warn(f"warning: session {self.session_id} not resumed "
                                        f"within {self.cfg.resume_timeout_s:.0f} s")
                    break
                self._sleep(min(8.0, 0.5 * 2 ** tries, self.cfg.resume_timeout_s - waited))
                tries += 1
                self.reconnects += 1
                resume_id = self.session_id
        except BaseException:
            if self._call is not None:
                self._call.cancel()
            raise
        finally:
            t_end = self._clock()
            self._stop.set()
            self._ready.set()
            with self._lock:
                self._lock.notify_all()
        if self._request_error is not None:
            raise self._request_error
        with self._lock:
            self.frames_lost += len(self._outstanding) if error is not None else 0
        t0 = self.t_start if self.t_start is not None else t_end
        received = self.collector.received_at
        first_pose = (received[0] - self._opened_at
                      if received and self._opened_at is not None else None)
        return TrackOutcome(self.collector, self.frames_sent, max(t_end - t0, 0.0), error,
                            reconnects=self.reconnects, frames_retracked=self.frames_retracked,
                            frames_lost=self.frames_lost, first_pose_s=first_pose)

    def _resumable(self, error: TrackStreamError) -> bool:
        return (self.cfg.resume and self.session_id is not None
                and error.code in RESUMABLE_CODES)

    def _run_call(self, resume_id: str | None) -> TrackStreamError | None:
        """One call of the stream (a resume when ``resume_id`` is set); its error."""
        with self._lock:
            self._attempt += 1
            attempt = self._attempt
            self._ready.set()  # the previous attempt's request thread stops waiting
            self._ready = threading.Event()
            self._lock.notify_all()
        if self._opened_at is None:
            self._opened_at = self._clock()
        call = self._stub.Track(self._requests(attempt, resume_id), metadata=self._metadata)
        self._call = call
        try:
            for response in call:
                self._on_response(response)
        except grpc.RpcError as e:
            if self._request_error is None:
                code = e.code().name if e.code() is not None else "UNKNOWN"
                return TrackStreamError(code, e.details() or "", self._target)
        return None

    def _on_response(self, response: tracking_pb2.TrackResponse) -> None:
        kind = response.WhichOneof("response")
        now = self._clock()
        frame = -1
        if kind == "pose":
            frame = int(response.pose.frame)
        elif kind == "error":
            frame = int(response.error.frame)
        if kind == "status" and response.status.state == "resumed":
            self._on_resumed(response.status)
        with self._lock:
            sent_at = self._outstanding.pop(frame, None) if frame >= 0 else None
            self._lock.notify_all()
        self.collector.add(response, now, sent_at,
                           frame / self.cfg.fps if frame >= 0 else None)
        if kind == "status":
            if response.status.session_id:
                self.session_id = response.status.session_id
            if self._listener is not None:
                self._listener.status(response.status)
            self._on_status(response.status)
            self._ready.set()
        elif kind == "pose" and self._listener is not None:
            self._listener.pose(response.pose)
        elif kind == "error":
            self._on_frame_error(response.error)
        if kind in ("pose", "error"):
            self._progress.answered(self.collector)

    def _on_resumed(self, s: tracking_pb2.SessionStatus) -> None:
        """The session resumed after frame ``s.last_frame``: forget the answers to
        the frames after it and queue those frames again."""
        last = int(s.last_frame) if s.HasField("last_frame") else -1
        with self._lock:
            retracked = self.collector.forget_after(last)
            self.frames_retracked += retracked
            again = [req for k, req in self._sent.items() if k > last]
            lost = max(0, self._next_index - 1 - last) - len(again)
            self.frames_lost += lost
            self._resend = deque(again)
            self._outstanding.clear()
            self._last_resumed = self._clock()
            self._lock.notify_all()
        self._progress.warn(f"warning: session {s.session_id} resumed after frame {last}: "
                            f"{len(again)} frames sent again, {lost} lost")

    def _on_status(self, s: tracking_pb2.SessionStatus) -> None:
        if s.recording_id:
            self.recording_id = s.recording_id
        was = self._semantic_available
        self._semantic_available = bool(s.semantic_available)
        if was is not None and was != s.semantic_available:
            state = "back" if s.semantic_available else "unavailable"
            msg = f": {s.message}" if s.message else ""
            self._progress.warn(f"warning: semantic proposals {state}{msg}")
        elif was is None and not s.semantic_available and s.message:
            self._progress.warn(f"warning: {s.message}")
        elif s.state == "tracking" and s.message and was == s.semantic_available:
            self._progress.warn(f"warning: {s.message}")  # e.g. the recording stopped

    def _on_frame_error(self, e: tracking_pb2.FrameError) -> None:
        if e.code == "FRAME_DROPPED":
            self._drops_warned += 1
            if self._drops_warned > 5:
                if self._drops_warned == 6:
                    self._progress.warn("warning: further dropped frames are counted in "
                                        "track.json, not printed")
                return
        self._progress.warn(f"warning: frame {e.frame}: {e.code}: {e.message}")
