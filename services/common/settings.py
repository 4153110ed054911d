"""Settings shared by every service, from environment variables (pydantic-settings).

Every variable is ``BREATHVL_`` + the field name in capitals; docs/configuration.md
has the table. Each service extends :class:`CommonSettings` with its own fields (the
gateway and the worker through :class:`JobSettings`, the QA jobs' fields they share).

A service's ``main`` reads its settings with :func:`load_settings`: a bad value or a
bad TLS file ends the process at start with one line naming the variable and the
problem (never a traceback, never the value of a secret).
"""

from __future__ import annotations

import re
import ssl
from pathlib import Path
from typing import TypeVar
from urllib.parse import quote, urlsplit, urlunsplit

from pydantic import Field, ValidationError, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from breathvl.errors import BreathVLError


class ConfigError(BreathVLError):
    """A setting that stops a service from starting; the message is one line that
    names the variable and the problem."""


class CommonSettings(BaseSettings):
    """Fields every service reads.

    Attributes:
        redis_url: where airway maps, sessions and jobs live.
        redis_password_file: a file holding Redis' password (``requirepass``; the
            compose secret ``redis_password``); it is put into ``redis_url``. Unset:
            the URL's own password, if any.
        bind: address the service listens on (``127.0.0.1`` outside containers).
        metrics_port: Prometheus ``/metrics`` port of gRPC-only services (0 = off).
        log_level: ``DEBUG``, ``INFO``, ``WARNING``, ``ERROR``.
        tls_cert, tls_key: PEM files; when both are set the server speaks TLS.
        tls_ca: PEM file of the CA that signed the internal services' certificates
            (the gateway verifies them with it; required with ``internal_tls``).
        internal_tls: the gateway talks TLS to the internal services.
        blas_threads, opencv_threads: threads of numpy's BLAS and of OpenCV in the
            process (0 = the library's default, one per core);
            :func:`breathvl.thread_pools.limit_thread_pools`.
    """

    # hide_input_in_errors: a validation error never prints the values (the API token)
    model_config = SettingsConfigDict(env_prefix="BREATHVL_", extra="ignore",
                                      hide_input_in_errors=True)

    redis_url: str = "redis://127.0.0.1:6379/0"
    redis_password_file: Path | None = None
    bind: str = "127.0.0.1"
    metrics_port: int = Field(default=0, ge=0, le=65535)
    log_level: str = "INFO"
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_ca: Path | None = None
    internal_tls: bool = False
    blas_threads: int = Field(default=1, ge=0, le=256)
    opencv_threads: int = Field(default=1, ge=0, le=256)

    @model_validator(mode="after")
    def _redis_password_into_url(self) -> CommonSettings:
        if self.redis_password_file is not None:
            path = self.redis_password_file
            try:
                password = Path(path).read_text().strip()
            except OSError as e:
                raise ValueError(f"BREATHVL_REDIS_PASSWORD_FILE={path}: cannot read the "
                                 f"file: {e.strerror}") from None
            if not password:
                raise ValueError(f"BREATHVL_REDIS_PASSWORD_FILE={path}: the file is empty")
            self.redis_url = redis_url_with_password(self.redis_url, password)
        return self


class JobSettings(CommonSettings):
    """Fields of the QA jobs that the gateway (which submits them) and the worker
    (which runs them) share.

    Attributes:
        data_dir: job uploads and results (``{data_dir}/jobs/{job_id}``, the same
            folder for the gateway and the workers).
        job_ttl_s: how long finished jobs and their results are kept, s.
    """

    data_dir: Path = Path("out/stack/data")
    job_ttl_s: int = Field(default=7 * 24 * 3600, ge=60)


def redis_url_with_password(url: str, password: str) -> str:
    """``url`` with ``password`` (URL-quoted; redis-py unquotes it) in place of its own."""
    parts = urlsplit(url)
    host = parts.netloc.rsplit("@", 1)[-1]
    user = parts.username or ""
    return urlunsplit(parts._replace(netloc=f"{quote(user, safe='')}:"
                                            f"{quote(password, safe='')}@{host}"))


_CERT = re.compile(rb"-----BEGIN CERTIFICATE-----")
_KEY = re.compile(rb"-----BEGIN (?:[A-Z]+ )?PRIVATE KEY-----")


def _read_pem(variable: str, path: Path, marker: re.Pattern[bytes], what: str) -> None:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"{variable}={path}: cannot read the file: "
                          f"{e.strerror or type(e).__name__}") from None
    if not marker.search(data):
        raise ConfigError(f"{variable}={path}: not a PEM {what} (no '-----BEGIN "
                          f"{'CERTIFICATE' if what != 'private key' else 'PRIVATE KEY'}"
                          "-----' block)")


class _EncryptedKey(Exception):
    pass


def _no_passphrase() -> str:
    raise _EncryptedKey


def check_tls(settings: CommonSettings) -> None:
    """Raise ConfigError (one line: the variable and the problem) unless the TLS
    settings can work: ``BREATHVL_TLS_CERT`` and ``BREATHVL_TLS_KEY`` both set or both
    unset, readable PEM files, an unencrypted key that belongs to the certificate;
    ``BREATHVL_INTERNAL_TLS`` with a readable PEM ``BREATHVL_TLS_CA``."""
    cert, key = settings.tls_cert, settings.tls_key
    if (cert is None) != (key is None):
        have, missing = (("BREATHVL_TLS_CERT", "BREATHVL_TLS_KEY") if key is None
                         else ("BREATHVL_TLS_KEY", "BREATHVL_TLS_CERT"))
        raise ConfigError(f"{have} is set but {missing} is not: TLS needs both (PEM "
                          "files), or neither for plaintext")
    if cert is not None and key is not None:
        _read_pem("BREATHVL_TLS_CERT", cert, _CERT, "certificate")
        _read_pem("BREATHVL_TLS_KEY", key, _KEY, "private key")
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            context.load_cert_chain(str(cert), str(key), password=_no_passphrase)
        except _EncryptedKey:
            raise ConfigError(f"BREATHVL_TLS_KEY={key}: the private key is encrypted; give "
                              "an unencrypted key (the services cannot ask for a "
                              "passphrase)") from None
        except ssl.SSLError as e:
            if "KEY_VALUES_MISMATCH" in str(e) or "key values mismatch" in str(e):
                raise ConfigError(f"BREATHVL_TLS_CERT={cert} and BREATHVL_TLS_KEY={key} do "
                                  "not match: the certificate is not for this key") from None
            raise ConfigError(f"BREATHVL_TLS_CERT={cert} / BREATHVL_TLS_KEY={key}: a PEM "
                              f"block is damaged, cannot load them ({e.reason or e})") from None
    if settings.internal_tls and settings.tls_ca is None:
        raise ConfigError("BREATHVL_INTERNAL_TLS is on but BREATHVL_TLS_CA is not set: give "
                          "the PEM file of the CA that signed the internal services' "
                          "certificates")
    if settings.tls_ca is not None:
        ca = settings.tls_ca
        _read_pem("BREATHVL_TLS_CA", ca, _CERT, "CA certificate")
        try:
            ssl.create_default_context(cafile=str(ca))
        except ssl.SSLError as e:
            raise ConfigError(f"BREATHVL_TLS_CA={ca}: a PEM block is damaged, cannot load "
                              f"it as a CA certificate ({e.reason or e})") from None


def settings_problem(e: ValidationError) -> str:
    """The first problem of a settings ValidationError, as one line naming the
    variable (its value is never shown)."""
    err = e.errors(include_input=False)[0]
    msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
    loc = err.get("loc") or ()
    if loc:
        return f"BREATHVL_{str(loc[0]).upper()}: {msg}"
    return msg


S = TypeVar("S", bound=CommonSettings)


def load_settings(cls: type[S], service: str) -> S:
    """The service's settings from the environment, checked (TLS files included).

    A bad setting ends the process with exit status 1 and one line on stderr,
    ``<service>: <VARIABLE>: <problem>`` (SystemExit)."""
    try:
        settings = cls()
        check_tls(settings)
    except ValidationError as e:
        raise SystemExit(f"{service}: {settings_problem(e)}") from None
    except ConfigError as e:
        raise SystemExit(f"{service}: {e}") from None
    return settings
