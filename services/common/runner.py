"""Running a gRPC service process until SIGTERM / SIGINT."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from typing import Any

from breathvl.thread_pools import limit_thread_pools
from services.common.grpc_server import Server
from services.common.logs import configure_logging
from services.common.metrics import serve_metrics
from services.common.settings import CommonSettings


def run_until_signal(server: Server, log: logging.Logger, grace: float = 3.0) -> None:
    """Block until SIGTERM or SIGINT, then stop ``server`` gracefully."""
    stop = threading.Event()

    def handle(signum: int, _frame: object) -> None:
        log.info("stopping", extra={"signal": signal.Signals(signum).name})
        stop.set()

    signal.signal(signal.SIGTERM, handle)
    signal.signal(signal.SIGINT, handle)
    stop.wait()
    server.stop(grace)
    log.info("stopped")


def run_service(name: str, settings: CommonSettings, serve: Callable[[Any], Server],
                **details: object) -> None:
    """The body of ``python -m services.<name>`` for a gRPC service: JSON logs,
    ``/metrics`` on ``metrics_port``, the server, then block until a signal."""
    log = configure_logging(name, settings.log_level)
    limit_thread_pools(settings.blas_threads, settings.opencv_threads)
    serve_metrics(settings.metrics_port, settings.bind)
    server = serve(settings)
    log.info("serving", extra={"port": server.port, **details})
    run_until_signal(server, log)
