"""The viewer's login cookie.

A browser cannot send the bearer header when it opens a page, so ``/viewer/login``
takes the API token in a form and sets a cookie that proves it was given: never the
token itself, but ``<expiry>.<mac>`` with ``mac`` the HMAC-SHA256, under a key of
the gateway's (``BREATHVL_VIEWER_COOKIE_KEY_FILE``, or random per process), of the
expiry and the token. Checking it needs the token and the key; it is compared in
constant time; it stops working at its expiry, when the token changes, or when the
key does. The cookie is HttpOnly, SameSite=Strict, Secure under TLS, and is
accepted only by the viewer's routes (``/viewer...``), never by ``/v1`` (a cookie
that a browser sends by itself would make the API open to cross-site requests).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from pathlib import Path

from services.common.settings import ConfigError

COOKIE_NAME = "breathvl_viewer"
MIN_KEY_BYTES = 16


def load_cookie_key(path: Path | None) -> bytes:
    """The key in ``path`` (stripped), or 32 random bytes when None. Raises
    ConfigError naming BREATHVL_VIEWER_COOKIE_KEY_FILE for an unreadable or short
    file."""
    if path is None:
        return secrets.token_bytes(32)
    try:
        key = Path(path).read_bytes().strip()
    except OSError as e:
        raise ConfigError(f"BREATHVL_VIEWER_COOKIE_KEY_FILE={path}: cannot read the file: "
                          f"{e.strerror or type(e).__name__}") from None
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(f"BREATHVL_VIEWER_COOKIE_KEY_FILE={path}: the key must be at least "
                          f"{MIN_KEY_BYTES} bytes")
    return key


class CookieSigner:
    """Makes and checks login cookies for ``token`` under ``key``, valid ``lifetime_s``."""

    def __init__(self, token: str, key: bytes, lifetime_s: int) -> None:
        self._token = token.encode()
        self._key = key
        self.lifetime_s = int(lifetime_s)

    def _mac(self, expires: int) -> str:
        msg = b"breathvl-viewer-v1|" + str(expires).encode() + b"|" + self._token
        return hmac.new(self._key, msg, hashlib.sha256).hexdigest()

    def token_matches(self, given: str) -> bool:
        """True when ``given`` (a login form's field) is the API token (constant time)."""
        return hmac.compare_digest(given.strip().encode(), self._token)

    def issue(self, now: float | None = None) -> str:
        """A fresh cookie value, expiring ``lifetime_s`` from ``now``."""
        expires = int((time.time() if now is None else now) + self.lifetime_s)
        return f"{expires}.{self._mac(expires)}"

    def valid(self, value: str | None, now: float | None = None) -> bool:
        """True for a cookie :meth:`issue` made under this token and key, unexpired."""
        if not value or "." not in value:
            return False
        expires_s, mac = value.split(".", 1)
        if not expires_s.isdigit() or len(expires_s) > 12:
            return False
        expires = int(expires_s)
        if expires < (time.time() if now is None else now):
            return False
        return hmac.compare_digest(mac.encode(), self._mac(expires).encode())
