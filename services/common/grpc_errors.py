"""One mapping from the library's errors to gRPC status codes, for every servicer."""

from __future__ import annotations

import logging
from typing import NoReturn

import grpc
import redis

from breathvl.errors import BackendUnavailable, BadFrame, InvalidAirwayMap
from services.common.metrics import ERRORS
from services.common.patients import InvalidPatientId, UnknownPatient

_KINDS: tuple[tuple[type[BaseException], grpc.StatusCode, str], ...] = (
    (UnknownPatient, grpc.StatusCode.NOT_FOUND, "unknown_patient"),
    (BadFrame, grpc.StatusCode.INVALID_ARGUMENT, "bad_frame"),
    (InvalidPatientId, grpc.StatusCode.INVALID_ARGUMENT, "invalid_patient_id"),
    (ValueError, grpc.StatusCode.INVALID_ARGUMENT, "invalid_argument"),
    (InvalidAirwayMap, grpc.StatusCode.FAILED_PRECONDITION, "invalid_map"),
    (BackendUnavailable, grpc.StatusCode.FAILED_PRECONDITION, "backend_unavailable"),
    (redis.RedisError, grpc.StatusCode.UNAVAILABLE, "redis"),
)


def status_for(exc: BaseException) -> tuple[grpc.StatusCode, str] | None:
    """(status, metrics label) for a known error, None for an unexpected one."""
    for cls, code, kind in _KINDS:
        if isinstance(exc, cls):
            return code, kind
    return None


def abort_for(context: grpc.ServicerContext, exc: Exception, service: str,
              what: str, log: logging.Logger) -> NoReturn:
    """End the call with the status of ``exc`` (counted in ``breathvl_errors_total``):
    a known error with its own message, an unexpected one as INTERNAL (logged with its
    traceback, only its type sent)."""
    known = status_for(exc)
    if known is None:
        ERRORS.labels(service, "internal").inc()
        log.exception(f"{what} failed")
        context.abort(grpc.StatusCode.INTERNAL, f"{what} failed: {type(exc).__name__}")
        raise AssertionError("unreachable: context.abort raises")
    code, kind = known
    ERRORS.labels(service, kind).inc()
    message = f"map store unavailable: {exc}" if kind == "redis" else str(exc)
    context.abort(code, message)
    raise AssertionError("unreachable: context.abort raises")
