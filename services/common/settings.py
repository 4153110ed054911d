"""Settings shared by every service, from environment variables (pydantic-settings).

Every variable is ``BREATHVL_`` + the field name in capitals; docs/configuration.md
has the table. Each service extends :class:`CommonSettings` with its own fields (the
gateway and the worker through :class:`JobSettings`, the QA jobs' fields they share).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class CommonSettings(BaseSettings):
    """Fields every service reads.

    Attributes:
        redis_url: where airway maps, sessions and jobs live.
        bind: address the service listens on (``127.0.0.1`` outside containers).
        metrics_port: Prometheus ``/metrics`` port of gRPC-only services (0 = off).
        log_level: ``DEBUG``, ``INFO``, ``WARNING``, ``ERROR``.
        tls_cert, tls_key: PEM files; when both are set the server speaks TLS.
        tls_ca: PEM file of the CA that signed the internal services' certificates
            (clients use it to verify them; unset = system roots when TLS is on).
        internal_tls: the gateway talks TLS to the internal services.
    """

    model_config = SettingsConfigDict(env_prefix="BREATHVL_", extra="ignore")

    redis_url: str = "redis://127.0.0.1:6379/0"
    bind: str = "127.0.0.1"
    metrics_port: int = Field(default=0, ge=0, le=65535)
    log_level: str = "INFO"
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_ca: Path | None = None
    internal_tls: bool = False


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
