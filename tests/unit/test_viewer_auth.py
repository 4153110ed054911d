"""The viewer's login cookie: a signed expiry, never the token; checked in full."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.common.settings import ConfigError
from services.gateway.viewer.auth import CookieSigner, load_cookie_key

TOKEN = "viewer-test-token-0123456789"
KEY = b"k" * 32
NOW = 1_800_000_000.0


def test_an_issued_cookie_is_valid_until_its_expiry_and_holds_no_token() -> None:
    s = CookieSigner(TOKEN, KEY, lifetime_s=3600)
    value = s.issue(now=NOW)
    assert TOKEN not in value
    expires, mac = value.split(".")
    assert int(expires) == NOW + 3600 and len(mac) == 64
    assert s.valid(value, now=NOW + 3599)
    assert not s.valid(value, now=NOW + 3601)


def test_a_cookie_fails_with_another_token_key_or_a_forged_expiry() -> None:
    value = CookieSigner(TOKEN, KEY, 3600).issue(now=NOW)
    assert not CookieSigner(TOKEN + "x", KEY, 3600).valid(value, now=NOW)
    assert not CookieSigner(TOKEN, b"other" * 8, 3600).valid(value, now=NOW)
    expires, mac = value.split(".")
    forged = f"{int(expires) + 86400}.{mac}"
    assert not CookieSigner(TOKEN, KEY, 3600).valid(forged, now=NOW)
    for junk in (None, "", "abc", ".", f"{expires}.", f"-1.{mac}", f"{expires}.{mac[:-1]}0",
                 TOKEN):
        assert not CookieSigner(TOKEN, KEY, 3600).valid(junk, now=NOW), junk


def test_the_form_token_is_compared_whole() -> None:
    s = CookieSigner(TOKEN, KEY, 3600)
    assert s.token_matches(TOKEN) and s.token_matches(f" {TOKEN}\n")
    assert not s.token_matches(TOKEN[:-1]) and not s.token_matches("")


def test_the_cookie_key_file_is_read_or_refused_with_the_variable(tmp_path: Path) -> None:
    good = tmp_path / "key"
    good.write_bytes(b"0123456789abcdef0123\n")
    assert load_cookie_key(good) == b"0123456789abcdef0123"
    short = tmp_path / "short"
    short.write_bytes(b"abc")
    with pytest.raises(ConfigError, match="BREATHVL_VIEWER_COOKIE_KEY_FILE=.*at least 16"):
        load_cookie_key(short)
    with pytest.raises(ConfigError, match="BREATHVL_VIEWER_COOKIE_KEY_FILE=.*cannot read"):
        load_cookie_key(tmp_path / "absent")
    a, b = load_cookie_key(None), load_cookie_key(None)
    assert len(a) == 32 and a != b  # random per process
