"""RecentVersions: a per-frame version check that does not ask Redis every frame."""

from __future__ import annotations

from typing import Any

import pytest

from services.common.maps import RecentVersions
from services.common.patients import UnknownPatient


class _Store:
    def __init__(self) -> None:
        self.calls = 0
        self.versions = {1, 2}

    def resolve(self, patient_id: str, version: int = 0) -> int:
        self.calls += 1
        if version <= 0:
            return max(self.versions)
        if version not in self.versions:
            raise UnknownPatient(f"airway map version {version} is not stored")
        return version


def test_an_explicit_version_is_looked_up_again_only_after_the_ttl() -> None:
    store, now = _Store(), [0.0]
    recent = RecentVersions(store, ttl_s=2.0, clock=lambda: now[0])  # type: ignore[arg-type]
    assert recent.resolve("P", 1) == 1 and store.calls == 1
    now[0] = 1.9
    assert recent.resolve("P", 1) == 1 and store.calls == 1
    store.versions.discard(1)   # deleted: refused once the entry is older than the TTL
    now[0] = 2.1
    with pytest.raises(UnknownPatient):
        recent.resolve("P", 1)
    assert store.calls == 2


def test_the_latest_version_is_always_looked_up() -> None:
    store: Any = _Store()
    recent = RecentVersions(store)
    assert recent.resolve("P", 0) == 2 and recent.resolve("P", 0) == 2
    assert store.calls == 2
