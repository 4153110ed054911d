"""The small helpers of services/common that need no network: auth, patient ids,
the build cache."""

from __future__ import annotations

import threading
import time

import pytest

from services.common.auth import MissingToken, bearer_matches, load_token
from services.common.lru import BuildCache
from services.common.patients import InvalidPatientId, check_patient_id, patient_tag


def test_patient_ids_are_strict_and_never_logged_verbatim() -> None:
    for ok in ("P1", "phantom-11", "a_b-C"):
        assert check_patient_id(ok) == ok
    for bad in ("", "-x", "../x", "a b", "x" * 65, "p\n1", "é"):
        with pytest.raises(InvalidPatientId, match="must match"):
            check_patient_id(bad)
    assert patient_tag("P1") != "P1" and len(patient_tag("P1")) == 10


def test_api_token_from_file_or_env(tmp_path) -> None:  # type: ignore[no-untyped-def]
    f = tmp_path / "token"
    f.write_text("file-token-0123456789\n")
    assert load_token("env-token-0123456789", f) == "file-token-0123456789"
    assert load_token("env-token-0123456789", None) == "env-token-0123456789"
    with pytest.raises(MissingToken, match="BREATHVL_API_TOKEN"):
        load_token(None, None)
    with pytest.raises(MissingToken, match="at least"):
        load_token("short", None)
    with pytest.raises(MissingToken, match="cannot read"):
        load_token(None, tmp_path / "absent")
    assert bearer_matches("Bearer env-token-0123456789", "env-token-0123456789")
    for header in (None, "", "env-token-0123456789", "Bearer wrong", "Basic env-token-0123456789"):
        assert not bearer_matches(header, "env-token-0123456789")


def test_build_cache_builds_each_key_once_and_evicts_the_least_recent() -> None:
    cache: BuildCache[int] = BuildCache(2)
    builds: list[str] = []

    def slow(key: str) -> int:
        builds.append(key)
        time.sleep(0.05)
        return len(builds)

    threads = [threading.Thread(target=cache.get, args=("a", lambda: slow("a")))
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert builds == ["a"]
    cache.get("b", lambda: slow("b"))
    cache.get("a", lambda: slow("a"))  # a is now the most recent
    cache.get("c", lambda: slow("c"))  # evicts b
    assert len(cache) == 2
    cache.get("b", lambda: slow("b"))
    assert builds == ["a", "b", "c", "b"]
    with pytest.raises(RuntimeError):
        cache.get("d", lambda: (_ for _ in ()).throw(RuntimeError("boom")))
    assert cache.get("d", lambda: 7) == 7
