"""One ``Track`` stream's frames, from the client's requests to the stream's
responses, declared in one place (:meth:`FramePipeline.compose`):

    requests ─▶ FrameReader (thread: decode, perception ahead, backpressure)
             ─▶ events ─▶ track (the session's tracker) ─▶ TrackedFrame
             ─▶ sinks (metrics, viewer, recording) ─▶ reply (status, proposal, pose)
             ─▶ checkpoint when due

Each received frame gets, in order: a ``SessionStatus`` when the semantic service's
availability changed, the ``SemanticProposal`` that reached it, its ``PoseUpdate``,
and a ``SessionStatus`` when its recording stopped; a frame that cannot be tracked
gets a ``FrameError`` and the session goes on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from breathvl.errors import BadFrame
from breathvl.tracking.tracker import FrameUpdate
from breathvl_wire.v1 import tracking_pb2
from services.common import wire
from services.common.metrics import ERRORS, FRAMES
from services.gateway.frame_sinks import (
    SERVICE,
    Checkpoints,
    FrameSink,
    Reply,
    TrackedFrame,
    frame_sinks,
    log,
)
from services.gateway.session import Session
from services.gateway.stages import SemanticUnavailable
from services.gateway.stream_events import (
    Decoded,
    FrameDropped,
    FrameReader,
    FrameReceived,
    Request,
    RequestRefused,
    StreamEnded,
    StreamEvent,
)
from services.gateway.viewer.publisher import ViewerPublisher


def frame_error(frame: int, code: str, message: str) -> tracking_pb2.TrackResponse:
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


def decode_ahead(session: Session, msg: tracking_pb2.Frame) -> Decoded:
    """Decode a frame as it is received (the stream's reader thread, while earlier
    frames are tracked), at the camera's working resolution
    (:func:`~services.common.wire.decode_image_reduced`: a large JPEG decodes at a fraction
    of the cost), and, for a method that registers, start its perception
    (:class:`~services.gateway.stages.PerceptionAhead`); the frame's BadFrame when it
    cannot be decoded. A frame whose index does not follow the last tracked one is
    not perceived ahead (it is refused when its turn comes). With a real scope's
    optics the frame is cropped to ``optics.crop`` (in the pixels of the frame as
    sent) on the way (:func:`~services.common.wire.decode_image_cropped`)."""
    c = session.camera
    k = c.intrinsics
    try:
        # straight to the working size: the perception and vlm services are sent it
        decoded = wire.frame_from_proto(msg, k.width, k.height, c.factor, crop=c.crop)
    except BadFrame as e:
        return e
    last = session.last_index
    if session.method.registers and (last is None or decoded[1] > last):
        session.perception.ahead(decoded[0])
    return decoded


@dataclass
class StreamEnd:
    """How the stream ended: ``by_client`` when the request stream ended without an
    error; ``normal`` once the ``closed`` status has also gone out on a live call
    (:meth:`FramePipeline.closed_sent`); ``lost_lease`` when another stream resumed
    the session.

    A half-close alone is not a normal end: when a client cancels, gRPC can end the
    request iterator as if it had half-closed and report the call active for a
    while longer, and the session would be taken for closed and its checkpoint
    deleted. A cancelled call never takes the next response, so the code after the
    ``closed`` status never runs there."""

    by_client: bool = False
    normal: bool = False
    lost_lease: bool = False


class FramePipeline:
    """The frames of one open session's stream (see the module docstring).

    Args:
        session: the open session.
        requests: the stream's requests after its OpenSession.
        checkpoints: the gateway's checkpoints.
        viewer: the live viewer's publisher (None: no viewer).
        active: whether the call is still active (the client has not gone).
    """

    def __init__(self, session: Session, requests: Iterator[Request], checkpoints: Checkpoints,
                 viewer: ViewerPublisher | None, active: Callable[[], bool]) -> None:
        self.session = session
        self.requests = requests
        self.checkpoints = checkpoints
        self.viewer = viewer
        self.active = active
        self.end = StreamEnd()
        self.compose()

    def compose(self) -> None:
        """The frame's way through the gateway, in one place."""
        session = self.session
        self.reader = FrameReader(self.requests, session.max_pending,
                                  wait=session.backpressure == "wait",
                                  decode=lambda msg: decode_ahead(session, msg),
                                  name=f"track-reader-{session.id[:8]}")
        self.sinks: list[FrameSink] = list(frame_sinks(self.viewer))
        self.reply = Reply()

    def start(self) -> None:
        self.reader.start()

    def close(self) -> None:
        self.reader.close()

    def next_event(self, timeout: float) -> StreamEvent | None:
        """The next event, None when none came within ``timeout`` s (the caller
        checks the call and the gateway's draining in between)."""
        return self.reader.next(timeout)

    def ended(self, event: StreamEnded) -> None:
        """The request stream ended (the client half-closed it, or went away)."""
        self.end.by_client = event.by_client

    def closed_sent(self) -> None:
        """The ``closed`` status was taken by a live call: a normal end when the
        client had half-closed the request stream (see :class:`StreamEnd`)."""
        self.end.normal = self.end.by_client and self.active()

    def handle(self, event: FrameReceived | FrameDropped | RequestRefused
               ) -> Iterator[tracking_pb2.TrackResponse]:
        """The responses to one event. Raises LeaseLost when the session was resumed
        by another stream."""
        session = self.session
        if isinstance(event, FrameDropped):
            session.frames_dropped += 1
            FRAMES.labels(SERVICE, "dropped").inc()
            yield frame_error(event.index, "FRAME_DROPPED",
                              f"dropped: {session.max_pending} frames were already waiting to "
                              "be tracked (the client sends faster than the gateway tracks)")
            return
        if isinstance(event, RequestRefused):
            self._rejected()
            yield frame_error(event.frame, event.code, event.message)
            return
        self.reader.taken()
        tracked = self.track(event)
        if isinstance(tracked, tracking_pb2.TrackResponse):
            yield tracked
            return
        notes = [r for sink in self.sinks for r in sink.tracked(session, tracked)]
        yield from self.reply.responses(session, tracked)
        yield from notes
        self.checkpoints.after_frame(session)

    def _rejected(self, bad_frame: bool = False) -> None:
        self.session.frames_rejected += 1
        FRAMES.labels(SERVICE, "rejected").inc()
        if bad_frame:
            ERRORS.labels(SERVICE, "bad_frame").inc()

    def track(self, event: FrameReceived) -> TrackedFrame | tracking_pb2.TrackResponse:
        """Track a received frame: its TrackedFrame, or the FrameError of a frame
        that cannot be tracked (out of order, undecodable, refused by a stage)."""
        session = self.session
        index = int(event.msg.index)
        if session.last_index is not None and index <= session.last_index:
            self._rejected()
            return frame_error(index, "BAD_FRAME", f"frame index {index} must be greater than "
                                                   f"the previous frame's {session.last_index}")
        try:
            if isinstance(event.decoded, BadFrame):
                raise event.decoded
            image, index, timestamp = event.decoded
            update = session.tracker.process(image, index, timestamp)
        except BadFrame as e:
            self._rejected(bad_frame=True)
            return frame_error(index, "BAD_FRAME", f"frame {index}: {e}")
        session.last_index = index
        session.frames_tracked += 1
        semantic_status = self._semantic_status()
        p = update.proposal
        proposal = None
        if p is not None and not isinstance(p, SemanticUnavailable):
            session.proposals += 1
            proposal = wire.proposal_to_proto(p)
        gateway_ms = (time.perf_counter() - event.received) * 1000.0
        return TrackedFrame(event.msg, image, update, pose_update(update, gateway_ms), proposal,
                            gateway_ms, semantic_status)

    def _semantic_status(self) -> tracking_pb2.SessionStatus | None:
        """A status when the semantic service's availability changed since the last
        frame (the session remembers it)."""
        session = self.session
        if session.semantic is None:
            return None
        ok, why = session.semantic.available
        if ok == session.semantic_available:
            return None
        session.semantic_available, session.semantic_message = ok, why
        log.warning("semantic service " + ("back" if ok else "unavailable"),
                    extra={"session": session.id, "reason": why})
        return session.status("tracking", why or "semantic service is available again")
