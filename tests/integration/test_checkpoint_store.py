"""services.gateway.checkpoints.CheckpointStore on a real redis-server: TTL, leases
(a resumed session's old stream cannot overwrite it), delete on a normal close."""

from __future__ import annotations

import redis

from services.gateway.checkpoints import CheckpointStore

SESSION = "ab" * 16


def test_a_checkpoint_is_written_renewed_and_expires(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)
    store = CheckpointStore(client, ttl_s=30)
    lease = store.new_lease()
    assert store.load(SESSION) is None and store.ttl(SESSION) == -2
    assert store.save(SESSION, lease, b'{"a":1}')
    assert store.load(SESSION) == b'{"a":1}'
    assert 0 < store.ttl(SESSION) <= 30
    client.expire(store.key(SESSION), 1000)
    assert store.save(SESSION, lease, b'{"a":2}')  # every write renews the TTL
    assert 0 < store.ttl(SESSION) <= 30
    assert store.delete(SESSION, lease)
    assert store.load(SESSION) is None


def test_a_claimed_session_refuses_the_old_streams_writes(redis_url: str) -> None:
    store = CheckpointStore(redis.Redis.from_url(redis_url), ttl_s=30)
    old, new = store.new_lease(), store.new_lease()
    assert store.claim(SESSION, new) is None  # nothing to resume
    assert store.save(SESSION, old, b"old")
    assert store.claim(SESSION, new) == b"old"
    assert not store.save(SESSION, old, b"stale")  # the old stream must stop
    assert not store.delete(SESSION, old)
    assert store.load(SESSION) == b"old"
    assert store.save(SESSION, new, b"newer")
    assert store.load(SESSION) == b"newer"
    assert store.delete(SESSION, new)
