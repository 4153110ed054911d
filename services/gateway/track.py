"""The gRPC ``Tracker`` service: the ``Track`` stream (see tracking.proto).

Per stream: the first request opens a :class:`~services.gateway.session.Session`;
a reader thread takes the client's frames into a queue that holds at most
``max_pending_frames`` frames (never an unbounded queue): with ``backpressure``
``drop`` a frame arriving when it is full is dropped and answered by ``FrameError
FRAME_DROPPED``; with ``wait`` the reader stops reading until a frame is tracked,
and gRPC's flow control holds the client's sends. The stream's
own thread tracks the frames in order and answers, per frame, a ``SessionStatus``
when the semantic service's availability changed, the ``SemanticProposal`` that
reached this frame, and the ``PoseUpdate``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import grpc
import numpy as np
import redis
from google.protobuf.message import DecodeError
from numpy.typing import NDArray

from breathvl.errors import BadFrame
from breathvl.perception.working import working_factor
from breathvl.tracking.tracker import FrameUpdate
from breathvl_wire.v1 import tracking_pb2, tracking_pb2_grpc
from services.common import wire
from services.common.metrics import (
    CHECKPOINTS,
    ERRORS,
    FRAMES,
    PROPOSALS,
    SESSIONS,
    STAGE_LATENCY,
)
from services.common.patients import InvalidPatientId, UnknownPatient, patient_tag
from services.gateway.checkpoints import CheckpointStore
from services.gateway.recordings import Recording, RecordingQuota, RecordingRefused
from services.gateway.session import (
    Downstream,
    InvalidSession,
    MapVersionGone,
    Session,
    SessionNotFound,
    open_session,
    resume_session,
)
from services.gateway.stages import SemanticUnavailable
from services.gateway.viewer.publisher import ViewerPublisher

SERVICE = "gateway"
log = logging.getLogger("breathvl.gateway")

_END = ("end",)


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


def parse_request(data: bytes) -> Request:
    """The ``Track`` stream's request deserializer: never raises."""
    try:
        return tracking_pb2.TrackRequest.FromString(data)
    except DecodeError as e:
        return MalformedRequest(len(data), str(e) or "DecodeError")


def add_tracker_to_server(servicer: TrackerServicer, server: grpc.Server) -> None:
    """``add_TrackerServicer_to_server`` with :func:`parse_request` as the request
    deserializer."""
    handlers = {"Track": grpc.stream_stream_rpc_method_handler(
        servicer.Track, request_deserializer=parse_request,
        response_serializer=tracking_pb2.TrackResponse.SerializeToString)}
    name = tracking_pb2.DESCRIPTOR.services_by_name["Tracker"].full_name
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(name, handlers),))
    server.add_registered_method_handlers(name, handlers)


def _error(frame: int, code: str, message: str) -> tracking_pb2.TrackResponse:
    return tracking_pb2.TrackResponse(
        error=tracking_pb2.FrameError(frame=frame, code=code, message=message))


def pose_update(u: FrameUpdate, gateway_ms: float) -> tracking_pb2.PoseUpdate:
    """The wire form of one tracked frame (cost NaN when it was not registered; no
    tracking state, confidence or spread when the method does not estimate them)."""
    latency = dict(u.timing_ms)
    latency["gateway"] = gateway_ms
    return tracking_pb2.PoseUpdate(
        frame=u.frame, timestamp=u.timestamp, pose=wire.pose_to_proto(u.pose),
        branch=u.branch or "", insertion_depth=u.insertion_depth or 0.0,
        semantic_valid=u.semantic_valid, cost=math.nan if u.cost is None else u.cost,
        latency_ms=latency, status=str(u.status),
        landmarks=[wire.landmark_to_proto(d) for d in u.landmarks],
        **wire.quality_fields(u.quality))


Decoded = tuple[NDArray[np.uint8], int, float] | BadFrame
"""A received frame decoded (image, index, timestamp), or why it cannot be."""


def decode_ahead(session: Session, msg: tracking_pb2.Frame) -> Decoded:
    """Decode a frame as it is received (the stream's reader thread, while earlier
    frames are tracked), at the camera's working resolution
    (:func:`~breathvl.wire.decode_image_reduced`: a large JPEG decodes at a fraction
    of the cost), and, for a method that registers, start its perception
    (:class:`~services.gateway.stages.PerceptionAhead`); the frame's BadFrame when it
    cannot be decoded. A frame whose index does not follow the last tracked one is
    not perceived ahead (it is refused when its turn comes). With a real scope's
    optics the frame is cropped to ``optics.crop`` (in the pixels of the frame as
    sent) on the way (:func:`~breathvl.wire.decode_image_cropped`)."""
    k = session.intrinsics
    crop = session.optics.crop if session.optics is not None else None
    try:
        # straight to the working size: the perception and vlm services are sent it
        decoded = wire.frame_from_proto(msg, k.width, k.height,
                                        working_factor(k.width, k.height), crop=crop)
    except BadFrame as e:
        return e
    last = session.last_index
    if session.method.registers and (last is None or decoded[1] > last):
        session.perception.ahead(decoded[0])
    return decoded


def recording_summary(session: Session) -> dict[str, Any]:
    """The recording's ``track.json``: the session's counts."""
    return {"session_id": session.id, "method": session.method.name,
            "schedule": session.schedule, "map_version": session.version,
            "frames_tracked": session.frames_tracked, "frames_dropped": session.frames_dropped,
            "frames_rejected": session.frames_rejected, "proposals": session.proposals}


class TrackerServicer(tracking_pb2_grpc.TrackerServicer):
    """The ``Track`` stream. With ``checkpoints``, every session is checkpointed
    when it opens, every ``checkpoint_every`` tracked frames and when its stream
    ends abnormally (deleted when the client closes it normally), and
    ``OpenSession.resume_session_id`` resumes one; without, resume is refused
    (FAILED_PRECONDITION). With ``recordings`` (the quota of the recordings'
    folder), a session that asks (``options.record``) is recorded
    (:mod:`services.gateway.recordings`); without, it is told it is not. With
    ``viewer``, every session's open, tracked frames and close go to the live
    viewer (:mod:`services.gateway.viewer.publisher`: never blocks, never fails)."""

    def __init__(self, downstream: Downstream, max_sessions: int,
                 open_timeout_s: float = 10.0, checkpoints: CheckpointStore | None = None,
                 checkpoint_every: int = 5, recordings: RecordingQuota | None = None,
                 viewer: ViewerPublisher | None = None) -> None:
        self.downstream = downstream
        self.viewer = viewer
        self.recordings = recordings
        self.max_sessions = max_sessions
        self.open_timeout_s = open_timeout_s
        self.checkpoints = checkpoints
        self.checkpoint_every = max(1, int(checkpoint_every))
        self._slots = threading.BoundedSemaphore(max_sessions)
        self._draining = threading.Event()
        self._open_streams = 0
        self._streams_lock = threading.Condition()

    def drain(self, timeout_s: float) -> int:
        """Shut down without losing a session: every open stream checkpoints its
        session and ends with UNAVAILABLE (the client resumes it, here after a
        restart or on another gateway); new streams are refused. Waits up to
        ``timeout_s`` s; returns how many streams were still open then."""
        self._draining.set()
        deadline = time.monotonic() + timeout_s
        with self._streams_lock:
            while self._open_streams and time.monotonic() < deadline:
                self._streams_lock.wait(max(0.0, min(0.2, deadline - time.monotonic())))
            return self._open_streams

    def _save(self, session: Session, why: str) -> bool:
        """Checkpoint ``session``; False when another stream has resumed it since
        (this one must stop). A Redis failure is logged and tracking goes on."""
        session.checkpointed_at = session.frames_tracked
        if self.checkpoints is None:
            return True
        try:
            ok = self.checkpoints.save(session.id, session.lease, session.checkpoint())
        except redis.RedisError as e:
            ERRORS.labels(SERVICE, "checkpoint").inc()
            log.warning("session checkpoint failed", extra={"session": session.id,
                                                            "reason": str(e), "when": why})
            return True
        CHECKPOINTS.labels(SERVICE, why).inc()
        return ok

    def _checkpoint_due(self, session: Session) -> bool:
        """Every ``checkpoint_every`` tracked frames, at the first frame after which
        the tracker is settled (no overlapped vlm request running that the checkpoint
        would wait for: :meth:`Tracker.settled`), at the latest ``checkpoint_every``
        frames after that."""
        since = session.frames_tracked - session.checkpointed_at
        if since < self.checkpoint_every:
            return False
        return session.tracker.settled() or since >= 2 * self.checkpoint_every

    def _start_recording(self, session: Session) -> str | None:
        """Start (or, resumed, continue) the session's recording when it asks for
        one; a message for the stream when it cannot be recorded."""
        if session.resumed:
            if session.recording_state is None:
                return None
            if self.recordings is None:
                return "this gateway keeps no recordings: the rest of the session is not recorded"
            try:
                session.recording = Recording.resume(self.recordings.root, self.recordings,
                                                     session.recording_state)
            except (RecordingRefused, OSError) as e:
                return str(e)
            return None
        opened = tracking_pb2.OpenSession.FromString(session.opened_with)
        if not opened.options.record:
            return None
        if self.recordings is None:
            return "this gateway keeps no recordings: the session is not recorded"
        try:
            session.recording = Recording.start(
                self.recordings.root, self.recordings, session_id=session.id,
                patient_id=session.patient_id, version=session.version,
                method=session.method.name, schedule=session.schedule,
                amap=self.downstream.map(session.patient_id, session.version),
                open_msg=opened)
        except RecordingRefused as e:
            ERRORS.labels(SERVICE, "recording").inc()
            return str(e)
        return None

    def _forget(self, session: Session) -> None:
        if self.checkpoints is None:
            return
        try:
            self.checkpoints.delete(session.id, session.lease)
        except redis.RedisError as e:
            ERRORS.labels(SERVICE, "checkpoint").inc()
            log.warning("session checkpoint not deleted (it expires with its TTL)",
                        extra={"session": session.id, "reason": str(e)})

    def Track(self, request_iterator: Iterator[Request],  # noqa: N802
              context: grpc.ServicerContext) -> Iterator[tracking_pb2.TrackResponse]:
        if self._draining.is_set():
            ERRORS.labels(SERVICE, "draining").inc()
            context.abort(grpc.StatusCode.UNAVAILABLE,
                          "the gateway is shutting down: open the session on another gateway")
        if not self._slots.acquire(blocking=False):
            ERRORS.labels(SERVICE, "too_many_sessions").inc()
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"too many open Track sessions: the gateway holds at most "
                          f"{self.max_sessions} (BREATHVL_MAX_SESSIONS={self.max_sessions}); "
                          "try again when one has closed")
        with self._streams_lock:
            self._open_streams += 1
        try:
            yield from self._track(request_iterator, context)
        finally:
            self._slots.release()
            with self._streams_lock:
                self._open_streams -= 1
                self._streams_lock.notify_all()

    def _cancel_idle(self, context: grpc.ServicerContext) -> None:
        ERRORS.labels(SERVICE, "open_timeout").inc()
        log.info("track stream cancelled: no OpenSession within %.1f s", self.open_timeout_s)
        context.cancel()

    def _open(self, request_iterator: Iterator[Request],
              context: grpc.ServicerContext) -> Session:
        # a stream that holds a slot without opening is cancelled (its slot comes back)
        idle = threading.Timer(self.open_timeout_s, self._cancel_idle, (context,))
        idle.daemon = True
        idle.start()
        try:
            first = next(request_iterator)
        except StopIteration:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "empty stream: send OpenSession first")
        finally:
            idle.cancel()
        if isinstance(first, MalformedRequest):
            ERRORS.labels(SERVICE, "invalid_session").inc()
            context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                          f"the first request of a Track stream must be OpenSession: {first}")
            raise AssertionError("unreachable: context.abort raises")
        if first.WhichOneof("request") != "open":
            context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                          "the first request of a Track stream must be OpenSession")
        try:
            if first.open.resume_session_id:
                if self.checkpoints is None:
                    context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                  "this gateway keeps no session checkpoints: sessions "
                                  "cannot be resumed")
                assert self.checkpoints is not None
                return resume_session(first.open, self.downstream, self.checkpoints)
            return open_session(first.open, self.downstream)
        except SessionNotFound as e:
            ERRORS.labels(SERVICE, "resume_not_found").inc()
            context.abort(grpc.StatusCode.NOT_FOUND, str(e))
        except MapVersionGone as e:
            ERRORS.labels(SERVICE, "resume_map_gone").inc()
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(e))
        except UnknownPatient as e:
            ERRORS.labels(SERVICE, "unknown_patient").inc()
            context.abort(grpc.StatusCode.NOT_FOUND, str(e))
        except (InvalidPatientId, InvalidSession) as e:
            ERRORS.labels(SERVICE, "invalid_session").inc()
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except redis.RedisError as e:
            ERRORS.labels(SERVICE, "redis").inc()
            context.abort(grpc.StatusCode.UNAVAILABLE, f"map store unavailable: {e}")
        raise AssertionError("unreachable: context.abort raises")

    def _track(self, request_iterator: Iterator[Request],
               context: grpc.ServicerContext) -> Iterator[tracking_pb2.TrackResponse]:
        session = self._open(request_iterator, context)
        SESSIONS.labels(SERVICE).inc()
        log.info("session resumed" if session.resumed else "session opened",
                 extra={"session": session.id, "patient": patient_tag(session.patient_id),
                        "version": session.version, "method": session.method.name,
                        "schedule": session.schedule, "last_frame": session.last_index})
        if self.viewer is not None:
            self.viewer.opened(session)
        events: queue.Queue[tuple[Any, ...]] = queue.Queue()
        slots = threading.Semaphore(session.max_pending)  # frames received, not yet tracked
        closing = threading.Event()
        closed_by_client = threading.Event()  # the client half-closed: a normal end

        def read() -> None:
            try:
                for req in request_iterator:
                    if isinstance(req, MalformedRequest):
                        events.put(("error", 0, "BAD_FRAME", str(req)))
                        continue
                    kind = req.WhichOneof("request")
                    if kind != "frame":
                        events.put(("error", 0, "BAD_REQUEST",
                                    "OpenSession may be sent once, as the first request"
                                    if kind == "open" else
                                    "a TrackRequest with neither open nor frame set"))
                        continue
                    if session.backpressure == "wait":
                        while not slots.acquire(timeout=0.5):
                            if closing.is_set():
                                return
                        taken = True
                    else:
                        taken = slots.acquire(blocking=False)
                    if taken:
                        received = time.perf_counter()
                        events.put(("frame", req.frame, received, decode_ahead(session, req.frame)))
                    else:
                        events.put(("drop", req.frame.index))
                closed_by_client.set()
            except Exception:  # the client went away; the loop below ends the stream
                pass
            finally:
                events.put(_END)

        reader = threading.Thread(target=read, name=f"track-reader-{session.id[:8]}",
                                  daemon=True)
        normal_end = False
        lost_lease = False  # another stream resumed the session: its recording too
        try:
            note = self._start_recording(session)  # before the first checkpoint, which names it
            if not self._save(session, "open"):
                lost_lease = True
                context.abort(grpc.StatusCode.ABORTED,
                              f"session {session.id} was resumed by another stream")
            yield tracking_pb2.TrackResponse(status=session.status(
                "resumed" if session.resumed else "ready"))
            if note:
                yield tracking_pb2.TrackResponse(status=session.status("tracking", note))
            reader.start()
            while True:
                if self._draining.is_set():
                    self._save(session, "drain")
                    log.info("session checkpointed for shutdown", extra={"session": session.id})
                    context.abort(grpc.StatusCode.UNAVAILABLE,
                                  f"the gateway is shutting down: resume session {session.id} "
                                  "(OpenSession.resume_session_id)")
                try:
                    event = events.get(timeout=0.5)
                except queue.Empty:
                    if not context.is_active():
                        break
                    continue
                kind = event[0]
                if kind == "end":
                    normal_end = closed_by_client.is_set() and context.is_active()
                    break
                if kind == "drop":
                    session.frames_dropped += 1
                    FRAMES.labels(SERVICE, "dropped").inc()
                    yield _error(event[1], "FRAME_DROPPED",
                                 f"dropped: {session.max_pending} frames were already waiting "
                                 "to be tracked (the client sends faster than the gateway "
                                 "tracks)")
                    continue
                if kind == "error":
                    session.frames_rejected += 1
                    FRAMES.labels(SERVICE, "rejected").inc()
                    yield _error(event[1], event[2], event[3])
                    continue
                slots.release()
                yield from self._frame(session, event[1], event[2], event[3])
                if self._checkpoint_due(session) and not self._save(session, "frames"):
                    lost_lease = True
                    context.abort(grpc.StatusCode.ABORTED,
                                  f"session {session.id} was resumed by another stream")
            yield tracking_pb2.TrackResponse(status=session.status("closed"))
        finally:
            closing.set()
            if normal_end:
                self._forget(session)
            elif not lost_lease:
                self._save(session, "end")
            if session.recording is not None:
                if lost_lease:
                    session.recording.detach()
                else:
                    session.recording.close("complete" if normal_end else "interrupted",
                                            recording_summary(session))
            session.close()
            if self.viewer is not None:
                self.viewer.closed(session)
            SESSIONS.labels(SERVICE).dec()
            log.info("session closed", extra={"session": session.id,
                                              "frames": session.frames_tracked,
                                              "dropped": session.frames_dropped,
                                              "rejected": session.frames_rejected,
                                              "proposals": session.proposals})

    def _frame(self, session: Session, msg: tracking_pb2.Frame, received: float,
               decoded: Decoded) -> Iterator[tracking_pb2.TrackResponse]:
        index = int(msg.index)
        if session.last_index is not None and index <= session.last_index:
            session.frames_rejected += 1
            FRAMES.labels(SERVICE, "rejected").inc()
            yield _error(index, "BAD_FRAME", f"frame index {index} must be greater than the "
                                             f"previous frame's {session.last_index}")
            return
        try:
            if isinstance(decoded, BadFrame):
                raise decoded
            frame, index, timestamp = decoded
            update = session.tracker.process(frame, index, timestamp)
        except BadFrame as e:
            session.frames_rejected += 1
            FRAMES.labels(SERVICE, "rejected").inc()
            ERRORS.labels(SERVICE, "bad_frame").inc()
            yield _error(index, "BAD_FRAME", f"frame {index}: {e}")
            return
        session.last_index = index
        session.frames_tracked += 1
        FRAMES.labels(SERVICE, "tracked").inc()
        if session.semantic is not None:
            ok, why = session.semantic.available
            if ok != session.semantic_available:
                session.semantic_available, session.semantic_message = ok, why
                log.warning("semantic service " + ("back" if ok else "unavailable"),
                            extra={"session": session.id, "reason": why})
                yield tracking_pb2.TrackResponse(status=session.status(
                    "tracking", why or "semantic service is available again"))
        p = update.proposal
        proposal = None
        if p is not None and not isinstance(p, SemanticUnavailable):
            session.proposals += 1
            PROPOSALS.labels(SERVICE, "rejected" if p.rejected else "received").inc()
            if update.semantic_valid:
                PROPOSALS.labels(SERVICE, "used").inc()
            proposal = wire.proposal_to_proto(p)
            yield tracking_pb2.TrackResponse(proposal=proposal)
        for stage, ms in update.timing_ms.items():
            STAGE_LATENCY.labels(SERVICE, stage).observe(ms / 1000.0)
        gateway_ms = (time.perf_counter() - received) * 1000.0
        STAGE_LATENCY.labels(SERVICE, "gateway").observe(gateway_ms / 1000.0)
        pose = pose_update(update, gateway_ms)
        note = None if session.recording is None else session.recording.add(msg, pose, proposal)
        if self.viewer is not None:
            self.viewer.tracked(session, frame, pose)
        yield tracking_pb2.TrackResponse(pose=pose)
        if note:
            yield tracking_pb2.TrackResponse(status=session.status("tracking", note))
