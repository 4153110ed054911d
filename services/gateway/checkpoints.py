"""Session checkpoints in Redis, so that a ``Track`` session survives its gateway.

One key per session, ``<prefix>:session:<session id>``: a hash with the session's
checkpoint (``data``: JSON, :func:`services.gateway.session.session_checkpoint`,
no frames) and the ``lease`` of the stream that holds the session. Every write
renews the key's TTL; a session that nobody resumes is forgotten after it.

Leases make a resume safe when the old stream is not dead yet (a network cut the
gateway has not noticed, or another gateway replica): :meth:`CheckpointStore.claim`
gives the resuming stream a new lease, and from then on the old stream's
:meth:`~CheckpointStore.save` is refused (False), so that it stops instead of
overwriting the newer state.
"""

from __future__ import annotations

import uuid

import redis

# KEYS[1] the session key; ARGV: lease, data, ttl (s). 1 = written, 0 = another lease holds it
_SAVE = """
local cur = redis.call('HGET', KEYS[1], 'lease')
if cur and cur ~= ARGV[1] then return 0 end
redis.call('HSET', KEYS[1], 'lease', ARGV[1], 'data', ARGV[2])
redis.call('EXPIRE', KEYS[1], tonumber(ARGV[3]))
return 1
"""
# KEYS[1]; ARGV: new lease, ttl (s). The data, or false when there is no checkpoint
_CLAIM = """
local data = redis.call('HGET', KEYS[1], 'data')
if not data then return false end
redis.call('HSET', KEYS[1], 'lease', ARGV[1])
redis.call('EXPIRE', KEYS[1], tonumber(ARGV[2]))
return data
"""
# KEYS[1]; ARGV: lease. 1 = deleted, 0 = another lease holds it (or nothing there)
_DELETE = """
local cur = redis.call('HGET', KEYS[1], 'lease')
if cur and cur ~= ARGV[1] then return 0 end
return redis.call('DEL', KEYS[1])
"""


class CheckpointStore:
    """Session checkpoints with a TTL (``ttl_s`` seconds after the last write)."""

    def __init__(self, client: redis.Redis, ttl_s: int, prefix: str = "breathvl") -> None:
        if ttl_s < 1:
            raise ValueError(f"the checkpoint TTL must be at least 1 s, got {ttl_s}")
        self.redis = client
        self.ttl_s = int(ttl_s)
        self.prefix = prefix
        self._save = client.register_script(_SAVE)
        self._claim = client.register_script(_CLAIM)
        self._delete = client.register_script(_DELETE)

    def key(self, session_id: str) -> str:
        return f"{self.prefix}:session:{session_id}"

    @staticmethod
    def new_lease() -> str:
        return uuid.uuid4().hex

    def save(self, session_id: str, lease: str, data: bytes) -> bool:
        """Write the checkpoint under ``lease``; False (nothing written) when another
        stream has claimed the session since. Raises redis.RedisError."""
        return bool(self._save(keys=[self.key(session_id)], args=[lease, data, self.ttl_s]))

    def load(self, session_id: str) -> bytes | None:
        """The checkpoint, or None when there is none (closed normally, expired, or
        never written)."""
        raw = self.redis.hget(self.key(session_id), "data")
        return None if raw is None else bytes(raw)  # type: ignore[arg-type]

    def claim(self, session_id: str, lease: str) -> bytes | None:
        """Take the session over under ``lease`` (the previous holder's saves are
        refused from now on); the checkpoint, or None when there is none."""
        raw = self._claim(keys=[self.key(session_id)], args=[lease, self.ttl_s])
        return None if raw is None else bytes(raw)

    def delete(self, session_id: str, lease: str) -> bool:
        """Forget the session (it closed normally); False when another stream holds
        it."""
        return bool(self._delete(keys=[self.key(session_id)], args=[lease]))

    def ttl(self, session_id: str) -> int:
        """Seconds the checkpoint has left (-2: none, -1: no expiry)."""
        return int(self.redis.ttl(self.key(session_id)))  # type: ignore[arg-type]
