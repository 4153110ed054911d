"""What happens after a frame is tracked: the sinks of the ``Track`` stream.

The stream's frame handler (:class:`~services.gateway.pipeline.FramePipeline`)
tracks a frame into a :class:`TrackedFrame`, then hands it to each sink in turn:
the metrics, the live viewer and the recording (:func:`frame_sinks` declares them,
in order), before the stream's reply (:class:`Reply`: a status when the semantic
service's availability changed, the proposal that reached the frame, the pose) is
sent; after it, the checkpoint when one is due (:class:`Checkpoints`). A sink
returns the responses it adds to the stream after the pose (a recording that stops
says why).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import redis
from numpy.typing import NDArray

from breathvl.tracking.tracker import FrameUpdate
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common.metrics import CHECKPOINTS, ERRORS, FRAMES, PROPOSALS, STAGE_LATENCY
from services.gateway.checkpoints import CheckpointStore
from services.gateway.session import Session
from services.gateway.viewer.publisher import ViewerPublisher

SERVICE = "gateway"
log = logging.getLogger("breathvl.gateway")


@dataclass(frozen=True)
class TrackedFrame:
    """One frame the session's tracker took.

    Attributes:
        msg: the frame as the client sent it.
        image: the frame as tracked ((H, W, 3) uint8 RGB: cropped, at the working
            size when the gateway decoded it reduced).
        update: the tracker's update.
        pose: its wire form (with the gateway's latency).
        proposal: the vlm service's proposal that reached the frame, on the wire;
            None when none did (or the service did not answer).
        gateway_ms: from the frame's arrival to its pose, ms.
        semantic_status: a status when the semantic service's availability
            changed with this frame, None otherwise.
    """

    msg: tracking_pb2.Frame
    image: NDArray[np.uint8]
    update: FrameUpdate
    pose: tracking_pb2.PoseUpdate
    proposal: common_pb2.SemanticProposal | None
    gateway_ms: float
    semantic_status: tracking_pb2.SessionStatus | None = None


class FrameSink(Protocol):
    """A consumer of tracked frames."""

    def tracked(self, session: Session, frame: TrackedFrame
                ) -> list[tracking_pb2.TrackResponse]:
        """Take ``frame``; the responses to send after its pose (none for most)."""
        ...


class LeaseLost(Exception):
    """Another stream has resumed the session since: this stream must stop."""


class Reply:
    """The stream's answer to a tracked frame: a ``SessionStatus`` when the semantic
    service's availability changed, the ``SemanticProposal`` that reached the
    frame, then the ``PoseUpdate``."""

    def responses(self, session: Session, frame: TrackedFrame
                  ) -> Iterator[tracking_pb2.TrackResponse]:
        if frame.semantic_status is not None:
            yield tracking_pb2.TrackResponse(status=frame.semantic_status)
        if frame.proposal is not None:
            yield tracking_pb2.TrackResponse(proposal=frame.proposal)
        yield tracking_pb2.TrackResponse(pose=frame.pose)


class MetricsSink:
    """The gateway's Prometheus counters and latencies of a tracked frame."""

    def tracked(self, session: Session, frame: TrackedFrame
                ) -> list[tracking_pb2.TrackResponse]:
        FRAMES.labels(SERVICE, "tracked").inc()
        p = frame.update.proposal
        if frame.proposal is not None and p is not None:
            PROPOSALS.labels(SERVICE, "rejected" if p.rejected else "received").inc()
            if frame.update.semantic_valid:
                PROPOSALS.labels(SERVICE, "used").inc()
        for stage, ms in frame.update.timing_ms.items():
            STAGE_LATENCY.labels(SERVICE, stage).observe(ms / 1000.0)
        STAGE_LATENCY.labels(SERVICE, "gateway").observe(frame.gateway_ms / 1000.0)
        return []


class ViewerSink:
    """The live viewer's events (:mod:`services.gateway.viewer.publisher`: never
    blocks, never fails)."""

    def __init__(self, viewer: ViewerPublisher) -> None:
        self.viewer = viewer

    def tracked(self, session: Session, frame: TrackedFrame
                ) -> list[tracking_pb2.TrackResponse]:
        self.viewer.tracked(session, frame.image, frame.pose)
        return []


class RecordingSink:
    """The session's recording, when it has one: the frame as sent, its pose and
    proposal; a status when the recording stops (quota, disk full)."""

    def tracked(self, session: Session, frame: TrackedFrame
                ) -> list[tracking_pb2.TrackResponse]:
        if session.recording is None:
            return []
        note = session.recording.add(frame.msg, frame.pose, frame.proposal)
        if not note:
            return []
        return [tracking_pb2.TrackResponse(status=session.status("tracking", note))]


class Checkpoints:
    """The sessions' checkpoints in Redis (None: this gateway keeps none) and when
    they are due: every ``every`` tracked frames, at the first frame after which the
    tracker is settled (no overlapped vlm request running that the checkpoint would
    wait for: :meth:`Tracker.settled`), at the latest ``every`` frames after that.
    A Redis failure is logged and tracking goes on."""

    def __init__(self, store: CheckpointStore | None, every: int) -> None:
        self.store = store
        self.every = max(1, int(every))

    def save(self, session: Session, why: str) -> bool:
        """Checkpoint ``session``; False when another stream has resumed it since
        (this one must stop)."""
        session.checkpointed_at = session.frames_tracked
        if self.store is None:
            return True
        try:
            ok = self.store.save(session.id, session.lease, session.checkpoint())
        except redis.RedisError as e:
            ERRORS.labels(SERVICE, "checkpoint").inc()
            log.warning("session checkpoint failed", extra={"session": session.id,
                                                            "reason": str(e), "when": why})
            return True
        CHECKPOINTS.labels(SERVICE, why).inc()
        return ok

    def due(self, session: Session) -> bool:
        since = session.frames_tracked - session.checkpointed_at
        if since < self.every:
            return False
        return session.tracker.settled() or since >= 2 * self.every

    def forget(self, session: Session) -> None:
        """Delete a session's checkpoint (it closed normally)."""
        if self.store is None:
            return
        try:
            self.store.delete(session.id, session.lease)
        except redis.RedisError as e:
            ERRORS.labels(SERVICE, "checkpoint").inc()
            log.warning("session checkpoint not deleted (it expires with its TTL)",
                        extra={"session": session.id, "reason": str(e)})

    def after_frame(self, session: Session) -> None:
        """After a frame's reply: the checkpoint when due. Raises LeaseLost."""
        if self.due(session) and not self.save(session, "frames"):
            raise LeaseLost(session.id)


def frame_sinks(viewer: ViewerPublisher | None) -> Sequence[FrameSink]:
    """The sinks a tracked frame goes through, in order, before its reply."""
    sinks: list[FrameSink] = [MetricsSink()]
    if viewer is not None:
        sinks.append(ViewerSink(viewer))
    sinks.append(RecordingSink())
    return sinks
