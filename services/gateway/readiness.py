"""Readiness of the gateway: Redis answers and every internal service is SERVING
(:func:`check_ready`, what gates ``/readyz``), and whether QA jobs can run: a live
worker is registered in Redis (:func:`check_jobs`, reported beside, not gating: the
``Track`` stream and the map routes work without a worker).

Each dependency is checked with a short deadline, all at once, so that ``/readyz``
answers within about one deadline even when everything is down.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import grpc
import redis

from breathvl.semantic.backend import VLM_BACKENDS
from services.common.grpc_server import channel
from services.common.healthcheck import check_job_workers, serving_status
from services.gateway.settings import GatewaySettings

READY_TIMEOUT_S = 1.0
OK = "ok"
JOBS_UNAVAILABLE = "unavailable"


def check_redis(url: str, timeout: float = READY_TIMEOUT_S) -> str:
    """``ok`` when Redis answers PING within ``timeout`` s, else the reason."""
    client = redis.Redis.from_url(url, socket_connect_timeout=timeout, socket_timeout=timeout)
    try:
        client.ping()
        return OK
    except redis.RedisError as e:
        return f"unreachable: {e}"
    finally:
        client.close()


def check_grpc_health(target: str, timeout: float = READY_TIMEOUT_S, tls: bool = False,
                      ca: Path | None = None) -> str:
    """``ok`` when ``target``'s standard health service says SERVING, else the reason."""
    try:
        with channel(target, tls=tls, ca=ca) as ch:
            serving, status = serving_status(ch, "", timeout)
    except grpc.RpcError as e:
        code = e.code() if hasattr(e, "code") else None
        return f"unreachable ({code.name if code is not None else 'error'})"
    except (OSError, ValueError) as e:  # e.g. an unreadable CA file
        return f"cannot check: {e}"
    if not serving:
        return f"not serving ({status})"
    return OK


def check_jobs(url: str, timeout: float = READY_TIMEOUT_S) -> str:
    """``ok`` when a live RQ worker is registered on the job queue in the Redis at
    ``url``, else ``unavailable: <why>``."""
    client = redis.Redis.from_url(url, socket_connect_timeout=timeout, socket_timeout=timeout)
    try:
        alive, why = check_job_workers(client)
    except redis.RedisError as e:
        return f"{JOBS_UNAVAILABLE}: the job queue (Redis) does not answer: {e}"
    finally:
        client.close()
    return OK if alive else f"{JOBS_UNAVAILABLE}: {why}"


def check_ready(settings: GatewaySettings, timeout: float = READY_TIMEOUT_S,
                jobs: bool = False) -> dict[str, str]:
    """``{"redis", "perception", "registration", "vlm"}`` -> ``ok`` or the reason, and
    with ``jobs`` also ``"jobs"`` (:func:`check_jobs`), in the same deadline. With
    ``stages`` ``local`` the gateway perceives and registers itself: perception and
    registration are not checked (nor needed)."""
    checks: dict[str, Callable[[], str]] = {
        "redis": lambda: check_redis(settings.redis_url, timeout),
    }
    if jobs:
        checks["jobs"] = lambda: check_jobs(settings.redis_url, timeout)
    services = [("vlm", settings.vlm_target)]
    if settings.stages == "remote":
        services[:0] = [("perception", settings.perception_target),
                        ("registration", settings.registration_target)]
    for name, target in services:
        checks[name] = partial(check_grpc_health, target, timeout,
                               tls=settings.internal_tls, ca=settings.tls_ca)
    with ThreadPoolExecutor(max_workers=len(checks)) as pool:
        futures = {name: pool.submit(fn) for name, fn in checks.items()}
        return {name: f.result() for name, f in futures.items()}


def describe_semantic(target: str, timeout: float = READY_TIMEOUT_S, tls: bool = False,
                      ca: Path | None = None) -> dict[str, str]:
    """Which semantic backend the vlm service at ``target`` runs: ``{"backend"}``, and
    for ``openai`` also ``model``, ``base_url``, ``prompt`` and ``model_server`` (``ok``
    or why the model server does not answer for the model); ``{"error": why}`` when
    the vlm service does not answer. Reported beside the checks, never gating."""
    from breathvl_wire.v1 import semantic_pb2, semantic_pb2_grpc

    try:
        with channel(target, tls=tls, ca=ca) as ch:
            d = semantic_pb2_grpc.SemanticStub(ch).Describe(semantic_pb2.DescribeRequest(),
                                                            timeout=timeout)
    except grpc.RpcError as e:
        code = e.code() if hasattr(e, "code") else None
        return {"error": f"no answer ({code.name if code is not None else 'error'})"}
    except (OSError, ValueError) as e:
        return {"error": f"cannot check: {e}"}
    out = {"backend": d.backend}
    if d.backend in VLM_BACKENDS:
        out.update(model=d.model, base_url=d.base_url, prompt=d.prompt,
                   model_server=d.model_server)
    return out


def is_ready(checks: dict[str, str]) -> bool:
    """Every check but ``jobs`` is ``ok``."""
    return all(v == OK for k, v in checks.items() if k != "jobs")
