"""Publishing the ``Track`` sessions' viewer events to Redis, off the tracking path.

The tracking thread calls :meth:`ViewerPublisher.opened`, :meth:`~ViewerPublisher.tracked`
and :meth:`~ViewerPublisher.closed`; each puts a small tuple on a bounded queue and
returns (it never blocks, never raises: a full queue drops the event and counts it).
One background thread does the rest: the session's state in the registry (at most
once a second, and at open and close), the pose event on the session's channel
while someone is subscribed to it (``PUBSUB NUMSUB``, asked at most once a second),
and a JPEG thumbnail of the frame at most ``frame_fps`` a second per session (the
calling thread hands over the decoded frame only then). Redis errors are counted
and logged at most every 30 s; tracking never waits for Redis.
"""

from __future__ import annotations

import base64
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import redis
from numpy.typing import NDArray

from breathvl_wire.v1 import tracking_pb2
from services.common.metrics import VIEWER_EVENTS
from services.common.patients import patient_tag
from services.gateway.session import Session
from services.gateway.viewer.events import (
    CLOSED_TTL_S,
    REGISTRY_KEY,
    STATE_TTL_S,
    channel,
    encode,
    pose_event,
    state_key,
)

SERVICE = "gateway"
log = logging.getLogger("breathvl.gateway.viewer")

THUMBNAIL_WIDTH = 320
JPEG_QUALITY = 75
PATH_POINTS = 600  # the recent path kept in the state, positions
STATE_EVERY_S = 1.0
WATCH_CHECK_S = 1.0
FPS_WINDOW_S = 3.0
QUEUE_SIZE = 64
WARN_EVERY_S = 30.0


def thumbnail_jpeg(frame: NDArray[np.uint8], width: int = THUMBNAIL_WIDTH,
                   quality: int = JPEG_QUALITY) -> bytes:
    """An (H, W, 3) uint8 RGB frame as a JPEG at most ``width`` px wide (aspect kept)."""
    h, w = frame.shape[:2]
    small = frame if w <= width else cv2.resize(
        frame, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("cannot encode the thumbnail as JPEG")
    return buf.tobytes()


@dataclass
class _Live:
    """What the publisher keeps of one open session. ``watched`` and
    ``last_thumbnail`` are read and written by the tracking thread too (plain
    attribute access: atomic under the GIL)."""

    info: dict[str, Any]
    watched: bool = False
    last_thumbnail: float = -1e9
    checked_at: float = -1e9
    state_at: float = -1e9
    path: deque[list[float]] = field(default_factory=lambda: deque(maxlen=PATH_POINTS))
    times: deque[float] = field(default_factory=deque)
    last: dict[str, Any] | None = None


class ViewerPublisher:
    """Publishes the viewer events of this gateway's sessions (see
    :mod:`services.gateway.viewer.events`) through ``client`` (give it a short
    ``socket_timeout``: a slow Redis only fills the queue, whose overflow is
    dropped). ``frame_fps`` 0: no thumbnails."""

    def __init__(self, client: redis.Redis, frame_fps: float = 5.0,
                 queue_size: int = QUEUE_SIZE) -> None:
        self.client = client
        self.frame_interval = 1.0 / frame_fps if frame_fps > 0 else None
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(queue_size)
        self._live: dict[str, _Live] = {}
        self._warned_at = -1e9
        self._thread = threading.Thread(target=self._run, name="viewer-publisher", daemon=True)
        self._thread.start()

    # --- called by the tracking threads: never block, never raise ---

    def _put(self, item: tuple[Any, ...]) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            VIEWER_EVENTS.labels(SERVICE, "dropped").inc()

    def opened(self, session: Session) -> None:
        """A session opened (or resumed) on this gateway."""
        try:
            k = session.intrinsics
            info = {"session_id": session.id, "patient_id": session.patient_id,
                    "patient_tag": patient_tag(session.patient_id),
                    "map_version": session.version, "method": session.method.name,
                    "schedule": session.schedule, "fps_declared": session.fps,
                    "camera": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
                               "width": k.width, "height": k.height},
                    "orientation": session.tracker.tree.orientation or "",
                    "resumed": session.resumed, "opened_at": time.time()}
            self._live[session.id] = _Live(info)
            self._put(("open", session.id, self._counters(session)))
        except Exception:  # noqa: BLE001 - the viewer never fails a session
            VIEWER_EVENTS.labels(SERVICE, "failed").inc()

    def tracked(self, session: Session, frame: NDArray[np.uint8],
                pose: tracking_pb2.PoseUpdate) -> None:
        """A frame was tracked: ``frame`` as decoded (RGB), ``pose`` as answered.
        The frame goes to the queue only when a thumbnail is due."""
        try:
            live = self._live.get(session.id)
            if live is None:
                return
            now = time.monotonic()
            image = None
            if live.watched and self.frame_interval is not None and \
                    now - live.last_thumbnail >= self.frame_interval:
                live.last_thumbnail = now
                image = frame
            self._put(("pose", session.id, self._counters(session), pose, image, now))
        except Exception:  # noqa: BLE001
            VIEWER_EVENTS.labels(SERVICE, "failed").inc()

    def closed(self, session: Session) -> None:
        """The session's stream ended (on this gateway)."""
        try:
            self._put(("close", session.id, self._counters(session)))
        except Exception:  # noqa: BLE001
            VIEWER_EVENTS.labels(SERVICE, "failed").inc()

    @staticmethod
    def _counters(session: Session) -> dict[str, int]:
        return {"frames_tracked": session.frames_tracked,
                "frames_dropped": session.frames_dropped,
                "frames_rejected": session.frames_rejected}

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread after the events queued so far (waits ``timeout_s`` at most)."""
        try:
            self._queue.put(None, timeout=timeout_s)
        except queue.Full:
            return
        self._thread.join(timeout_s)

    # --- the publisher's thread ---

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._handle(item)
            except (redis.RedisError, OSError, ValueError) as e:
                VIEWER_EVENTS.labels(SERVICE, "failed").inc()
                if time.monotonic() - self._warned_at > WARN_EVERY_S:
                    self._warned_at = time.monotonic()
                    log.warning("viewer events not published (tracking goes on)",
                                extra={"reason": str(e) or type(e).__name__})
            except Exception:  # noqa: BLE001 - a bug here must not end the thread
                VIEWER_EVENTS.labels(SERVICE, "failed").inc()
                log.exception("viewer publisher error")

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind, session_id, counters = item[0], item[1], item[2]
        live = self._live.get(session_id)
        if live is None:
            return
        if kind == "open":
            self._write_state(live, "open", counters)
        elif kind == "pose":
            self._pose(live, counters, *item[3:])
        elif kind == "close":
            self._live.pop(session_id, None)
            self._write_state(live, "closed", counters)
            self.client.publish(channel(session_id), encode({"type": "closed", **counters}))
            VIEWER_EVENTS.labels(SERVICE, "published").inc()

    def _fps(self, live: _Live, now: float) -> float:
        live.times.append(now)
        while live.times and now - live.times[0] > FPS_WINDOW_S:
            live.times.popleft()
        if len(live.times) < 2:
            return 0.0
        return (len(live.times) - 1) / max(live.times[-1] - live.times[0], 1e-6)

    def _pose(self, live: _Live, counters: dict[str, int], pose: tracking_pb2.PoseUpdate,
              image: NDArray[np.uint8] | None, at: float) -> None:
        event = pose_event(pose)
        event.update(counters, fps=round(self._fps(live, at), 2), sent_at=time.time())
        live.path.append([round(v, 2) for v in event["position"]])
        live.last = event
        now = time.monotonic()
        if now - live.checked_at >= WATCH_CHECK_S:
            live.checked_at = now
            subscribers = self.client.pubsub_numsub(channel(live.info["session_id"]))
            live.watched = bool(subscribers and int(subscribers[0][1]) > 0)
        if live.watched:
            if image is not None:
                event = dict(event, jpeg=base64.b64encode(thumbnail_jpeg(image)).decode())
            self.client.publish(channel(live.info["session_id"]), encode(event))
            VIEWER_EVENTS.labels(SERVICE, "published").inc()
        if now - live.state_at >= STATE_EVERY_S:
            self._write_state(live, "tracking", counters)

    def _write_state(self, live: _Live, state: str, counters: dict[str, int]) -> None:
        live.state_at = time.monotonic()
        ttl = CLOSED_TTL_S if state == "closed" else STATE_TTL_S
        last = live.last
        fps = 0.0 if state == "closed" or last is None else float(last["fps"])
        body = dict(live.info, state=state, **counters, fps=fps, last=last,
                    path=list(live.path), updated_at=time.time())
        sid = live.info["session_id"]
        pipe = self.client.pipeline(transaction=False)
        pipe.set(state_key(sid), encode(body), ex=ttl)
        pipe.zadd(REGISTRY_KEY, {sid: time.time() + ttl})
        pipe.execute()
