"""One session's live events for a browser, as server-sent events.

:meth:`ViewerHub.events` subscribes to the session's Redis channel (any replica's
sessions: see :mod:`services.gateway.viewer.events`) and yields:

- ``state``: first, the session's state from the registry (its recent path too),
  read once subscribed (the publisher learns of a new watcher within a second:
  the poses of that second may be missing);
- ``pose``: each pose event as published (with the frame's ``jpeg`` now and then);
- ``view``: ``{"frame", "jpeg"}``, the virtual view at that frame's pose, rendered
  here at most ``render_fps`` a second (the latest pose wins; the last one is always
  rendered), in a worker thread;
- ``closed``: the session ended; the stream ends after it.

A comment line every 15 s keeps proxies from closing an idle stream; a session
whose state expired then (its gateway went away without closing it) ends the
stream with ``closed`` (``{"expired": true}``).
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

import anyio
import numpy as np
import redis
import redis.asyncio as aredis

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from services.common.lru import BuildCache
from services.common.maps import MapStore
from services.common.metrics import ERRORS
from services.gateway.viewer.events import channel, state_key
from services.gateway.viewer.render import VirtualView

SERVICE = "gateway"
KEEPALIVE_S = 15.0
POLL_S = 0.1
log = logging.getLogger("breathvl.gateway.viewer")


def sse(event: str, data: str) -> bytes:
    """One server-sent event (``data`` is one line of JSON)."""
    return f"event: {event}\ndata: {data}\n\n".encode()


class ViewerHub:
    """The viewer's shared pieces in one REST process: an asyncio Redis client for
    the subscriptions, the map store (sync, used in threads) and the virtual views
    (at most 4 maps x cameras in memory)."""

    def __init__(self, redis_url: str, store: MapStore, render_fps: float) -> None:
        self.aredis = aredis.Redis.from_url(redis_url, socket_connect_timeout=2.0,
                                            health_check_interval=30)
        self.store = store
        self.render_interval = 1.0 / render_fps if render_fps > 0 else None
        self.views: BuildCache[VirtualView] = BuildCache(4)
        self.maps: BuildCache[AirwayMap] = BuildCache(4)

    async def close(self) -> None:
        await self.aredis.aclose()

    def map(self, patient_id: str, version: int) -> AirwayMap:
        """The session's map (cached; blocking: call it in a thread)."""
        return self.maps.get((patient_id, version),
                             lambda: self.store.get(patient_id, version)[0])

    def _view(self, state: dict[str, Any]) -> VirtualView:
        cam = state["camera"]
        k = Intrinsics(fx=cam["fx"], fy=cam["fy"], cx=cam["cx"], cy=cam["cy"],
                       width=int(cam["width"]), height=int(cam["height"]))
        key = (state["patient_id"], int(state["map_version"]), k)
        return self.views.get(key, lambda: VirtualView(
            self.map(state["patient_id"], int(state["map_version"])), k))

    def render(self, state: dict[str, Any], pose: dict[str, Any]) -> str:
        """The virtual view at ``pose`` (a pose event) as a ``view`` event's JSON
        (blocking: call it in a thread)."""
        rotation = np.asarray(pose["rotation"], dtype=np.float64).reshape(3, 3)
        jpeg = self._view(state).jpeg(rotation, np.asarray(pose["position"], dtype=np.float64))
        return json.dumps({"frame": pose["frame"], "jpeg": base64.b64encode(jpeg).decode()})

    async def _render(self, state: dict[str, Any], pose: dict[str, Any]) -> bytes | None:
        try:
            return sse("view", await asyncio.to_thread(self.render, state, pose))
        except (redis.RedisError, ValueError, KeyError) as e:
            ERRORS.labels(SERVICE, "viewer_render").inc()
            log.warning("virtual view not rendered", extra={"session": state.get("session_id"),
                                                            "reason": str(e)})
            return None

    async def _closed(self, state: dict[str, Any]) -> AsyncIterator[bytes]:
        """A closed session's stream: its state, its last view, ``closed``."""
        yield sse("state", json.dumps(state))
        last = state.get("last")
        if last is not None and self.render_interval is not None and \
                (view := await self._render(state, last)) is not None:
            yield view
        yield sse("closed", json.dumps({"frames_tracked": state.get("frames_tracked")}))

    async def events(self, state: dict[str, Any]) -> AsyncIterator[bytes]:
        """The session's events from now on (``state``: its registry state)."""
        session_id = state["session_id"]
        if state.get("state") == "closed":
            async for chunk in self._closed(state):
                yield chunk
            return
        pubsub = self.aredis.pubsub()
        try:
            await pubsub.subscribe(channel(session_id))
            # read again once subscribed: no event falls between the state and the stream
            raw = await self.aredis.get(state_key(session_id))
            if raw is not None:
                state = json.loads(raw)
        except (redis.RedisError, OSError):
            await pubsub.aclose()
            raise
        if state.get("state") == "closed":
            await pubsub.aclose()
            async for chunk in self._closed(state):
                yield chunk
            return
        yield sse("state", json.dumps(state))
        pending = state.get("last") if self.render_interval is not None else None
        task: asyncio.Task[bytes | None] | None = None
        rendered_at = -1e9
        alive_at = time.monotonic()
        try:
            while True:
                msg = await pubsub.get_message(ignore_subscribe_messages=True, timeout=POLL_S)
                now = time.monotonic()
                closed = None
                if msg is not None and msg.get("type") == "message":
                    data = msg["data"].decode() if isinstance(msg["data"], bytes) else msg["data"]
                    event = json.loads(data)
                    if event.get("type") == "closed":
                        closed = data
                    else:
                        yield sse("pose", data)
                        alive_at = now
                        if self.render_interval is not None:
                            pending = event
                if task is not None and (task.done() or closed is not None):
                    view = await task
                    task = None
                    if view is not None:
                        yield view
                if pending is not None and task is None and self.render_interval is not None \
                        and (closed is not None or now - rendered_at >= self.render_interval):
                    rendered_at = now
                    task = asyncio.create_task(self._render(state, pending))
                    pending = None
                if closed is not None:
                    if task is not None and (view := await task) is not None:
                        yield view
                    task = None
                    yield sse("closed", closed)
                    return
                if now - alive_at >= KEEPALIVE_S:
                    alive_at = now
                    if not await self.aredis.exists(state_key(session_id)):
                        # its gateway went away without closing it: the state expired
                        yield sse("closed", json.dumps({"expired": True}))
                        return
                    yield b": keep-alive\n\n"
        finally:
            if task is not None:
                task.cancel()
            # the browser went away: the response's cancel scope cancels every await
            # here unless shielded, and the subscription's connection would leak
            with anyio.CancelScope(shield=True):
                try:
                    await pubsub.aclose()
                except (redis.RedisError, OSError):
                    pass
