"""The viewer's events on Redis: key names, the event format, registry reads.

Every gateway replica publishes its ``Track`` sessions here
(:class:`~services.gateway.viewer.publisher.ViewerPublisher`), so that the viewer
of any replica sees every session:

- ``breathvl:viewer:session:{id}``: the session's state, JSON (:func:`session_state`
  shape), rewritten at most once a second while it is tracked, with a TTL of
  :data:`STATE_TTL_S` (a gateway that dies leaves no session behind for long);
  kept :data:`CLOSED_TTL_S` after the session closes (``state`` ``closed``);
- ``breathvl:viewer:sessions``: a sorted set of the session ids, scored by the time
  their state expires (the registry: listing needs no SCAN);
- ``breathvl:viewer:events:{id}``: the pub/sub channel of the session's events,
  JSON objects with a ``type``: ``pose`` (every tracked frame while someone
  watches; with ``jpeg``, a base64 JPEG thumbnail of the frame, at most
  ``BREATHVL_VIEWER_FRAME_FPS`` a second) and ``closed`` (the session ended).

A pose event: ``frame``, ``timestamp`` (s, as sent), ``position`` (mm, the map's
frame), ``rotation`` (camera-to-map 3x3, row-major, 9 numbers), ``branch``,
``insertion_depth``, ``status``, ``tracking_state`` (``""`` when the method gives
none), ``confidence`` and ``position_spread_mm`` (null then), ``latency_ms`` (per
stage), ``frames_tracked``, ``frames_dropped``, ``frames_rejected``, ``fps``
(tracked frames per second over the last seconds), ``sent_at`` (unix s).
"""

from __future__ import annotations

import json
import math
import re
import time
from typing import Any

import redis

from breathvl_wire.v1 import tracking_pb2

PREFIX = "breathvl:viewer"
REGISTRY_KEY = f"{PREFIX}:sessions"
STATE_TTL_S = 30
CLOSED_TTL_S = 120
SESSION_ID = re.compile(r"[0-9a-f]{32}")


def state_key(session_id: str) -> str:
    return f"{PREFIX}:session:{session_id}"


def channel(session_id: str) -> str:
    return f"{PREFIX}:events:{session_id}"


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def pose_event(pose: tracking_pb2.PoseUpdate) -> dict[str, Any]:
    """The pose fields of a pose event (see the module's docstring) from the
    ``PoseUpdate`` the client got; NaN and infinite numbers become null."""
    p = pose.pose.position
    return {
        "type": "pose", "frame": int(pose.frame), "timestamp": _finite(pose.timestamp),
        "position": [float(p.x), float(p.y), float(p.z)],
        "rotation": [float(v) for v in pose.pose.rotation],
        "branch": pose.branch, "insertion_depth": _finite(pose.insertion_depth),
        "status": pose.status, "tracking_state": pose.tracking_state,
        "confidence": _finite(pose.confidence) if pose.HasField("confidence") else None,
        "position_spread_mm": (_finite(pose.position_spread_mm)
                               if pose.HasField("position_spread_mm") else None),
        "latency_ms": {k: round(float(v), 3) for k, v in sorted(pose.latency_ms.items())
                       if math.isfinite(v)},
    }


def encode(event: dict[str, Any]) -> str:
    """An event as one line of JSON (no NaN: the browser's JSON.parse refuses it)."""
    return json.dumps(event, separators=(",", ":"), allow_nan=False)


def read_state(client: redis.Redis, session_id: str) -> dict[str, Any] | None:
    """The state of ``session_id`` (with its recent ``path``), None when the
    registry holds none (unknown, or expired)."""
    if not SESSION_ID.fullmatch(session_id):
        return None
    raw = client.get(state_key(session_id))
    if raw is None:
        return None
    state: dict[str, Any] = json.loads(raw)
    return state


def list_states(client: redis.Redis, now: float | None = None) -> list[dict[str, Any]]:
    """The states of every session in the registry (open ones first, then closed;
    newest first within each), without their paths. Expired ids are removed from
    the registry on the way."""
    now = time.time() if now is None else now
    client.zremrangebyscore(REGISTRY_KEY, "-inf", now)
    ids = [i.decode() if isinstance(i, bytes) else str(i)
           for i in client.zrangebyscore(REGISTRY_KEY, now, "+inf")]
    if not ids:
        return []
    states = []
    for raw in client.mget([state_key(i) for i in ids]):
        if raw is None:
            continue
        s = json.loads(raw)
        s.pop("path", None)
        states.append(s)
    states.sort(key=lambda s: (s.get("state") == "closed", -float(s.get("opened_at", 0))))
    return states
