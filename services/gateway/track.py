"""The gRPC ``Tracker`` service: the ``Track`` stream (see tracking.proto).

Per stream: the first request opens (or resumes) a
:class:`~services.gateway.session.Session`; its frames then go through the
session's :class:`~services.gateway.pipeline.FramePipeline` (a reader thread that
decodes and holds at most ``max_pending_frames`` frames, the tracker, the sinks,
the reply). This module holds the stream's life: the session slots, the open,
the recording's start, the checkpoints at open, drain and end, and the close.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

import grpc
import redis
from google.protobuf.message import DecodeError

from breathvl_wire.v1 import tracking_pb2, tracking_pb2_grpc
from services.common.metrics import ERRORS, SESSIONS
from services.common.patients import InvalidPatientId, UnknownPatient, patient_tag
from services.gateway.checkpoints import CheckpointStore
from services.gateway.frame_sinks import Checkpoints, LeaseLost
from services.gateway.pipeline import FramePipeline, StreamEnd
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
from services.gateway.stream_events import MalformedRequest, Request, StreamEnded
from services.gateway.viewer.publisher import ViewerPublisher

SERVICE = "gateway"
log = logging.getLogger("breathvl.gateway")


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
        self.checkpoints = Checkpoints(checkpoints, checkpoint_every)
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
                store = self.checkpoints.store
                if store is None:
                    context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                  "this gateway keeps no session checkpoints: sessions "
                                  "cannot be resumed")
                assert store is not None
                return resume_session(first.open, self.downstream, store)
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
        self._opened(session)
        frames = FramePipeline(session, request_iterator, self.checkpoints, self.viewer,
                               active=context.is_active)
        end = frames.end
        try:
            note = self._start_recording(session)  # before the first checkpoint, which names it
            if not self.checkpoints.save(session, "open"):
                end.lost_lease = True
                self._abort_resumed(session, context)
            yield tracking_pb2.TrackResponse(status=session.status(
                "resumed" if session.resumed else "ready"))
            if note:
                yield tracking_pb2.TrackResponse(status=session.status("tracking", note))
            frames.start()
            while True:
                if self._draining.is_set():
                    self.checkpoints.save(session, "drain")
                    log.info("session checkpointed for shutdown", extra={"session": session.id})
                    context.abort(grpc.StatusCode.UNAVAILABLE,
                                  f"the gateway is shutting down: resume session {session.id} "
                                  "(OpenSession.resume_session_id)")
                event = frames.next_event(timeout=0.5)
                if event is None:
                    if not context.is_active():
                        break
                    continue
                if isinstance(event, StreamEnded):
                    frames.ended(event)
                    break
                try:
                    yield from frames.handle(event)
                except LeaseLost:
                    end.lost_lease = True
                    self._abort_resumed(session, context)
            yield tracking_pb2.TrackResponse(status=session.status("closed"))
            frames.closed_sent()
        finally:
            frames.close()
            self._closed(session, end)

    def _abort_resumed(self, session: Session, context: grpc.ServicerContext) -> None:
        context.abort(grpc.StatusCode.ABORTED,
                      f"session {session.id} was resumed by another stream")

    def _opened(self, session: Session) -> None:
        SESSIONS.labels(SERVICE).inc()
        log.info("session resumed" if session.resumed else "session opened",
                 extra={"session": session.id, "patient": patient_tag(session.patient_id),
                        "version": session.version, "method": session.method.name,
                        "schedule": session.schedule, "last_frame": session.last_index})
        if self.viewer is not None:
            self.viewer.opened(session)

    def _closed(self, session: Session, end: StreamEnd) -> None:
        """The session's end: its checkpoint deleted (a normal end) or saved (unless
        another stream holds it), its recording closed, the session closed."""
        if end.normal:
            self.checkpoints.forget(session)
        elif not end.lost_lease:
            self.checkpoints.save(session, "end")
        if session.recording is not None:
            if end.lost_lease:
                session.recording.detach()
            else:
                session.recording.close("complete" if end.normal else "interrupted",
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
