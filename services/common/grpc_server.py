"""One way to start a gRPC server: health checking, reflection, optional TLS.

Every service's server comes from :func:`start_server`, so they all answer the
standard ``grpc.health.v1.Health`` (``grpc_health_probe``, compose health checks)
and server reflection (``grpcurl``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest message accepted: a raw 1920×1080 RGB frame is 6.2 MB."""

INTERNAL_CONNECTION_AGE_S = 30.0
"""Connections to the internal services are recycled after this long, so that the
gateways' round-robin channels find replicas an autoscaler added (docs/kubernetes.md)."""


class Server:
    """A started gRPC server and its health servicer."""

    def __init__(self, server: grpc.Server, health_servicer: health.HealthServicer,
                 port: int, names: Sequence[str]) -> None:
        self.server = server
        self.health = health_servicer
        self.port = port
        self.names = list(names)

    def set_serving(self, serving: bool) -> None:
        status = (health_pb2.HealthCheckResponse.SERVING if serving
                  else health_pb2.HealthCheckResponse.NOT_SERVING)
        for name in [*self.names, ""]:
            self.health.set(name, status)

    def stop(self, grace: float = 2.0) -> None:
        self.set_serving(False)
        self.server.stop(grace).wait()

    def wait(self) -> None:
        self.server.wait_for_termination()


def server_credentials(cert: Path | None, key: Path | None) -> grpc.ServerCredentials | None:
    """TLS credentials when both PEM paths are set; None (plaintext) when neither is."""
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise ValueError("TLS needs both BREATHVL_TLS_CERT and BREATHVL_TLS_KEY")
    return grpc.ssl_server_credentials([(Path(key).read_bytes(), Path(cert).read_bytes())])


def start_server(bind: str, port: int,
                 add_servicers: Callable[[grpc.Server], None], service_names: Sequence[str],
                 max_workers: int = 8, interceptors: Sequence[Any] = (),
                 tls_cert: Path | None = None, tls_key: Path | None = None,
                 max_connection_age_s: float | None = None) -> Server:
    """Start a server on ``bind:port`` (0 = a free port) with ``add_servicers``'
    services plus health and reflection; returns it with its actual port.

    ``max_connection_age_s``: connections are closed (gracefully, 10 s to finish
    their calls) after this long, so that clients re-resolve DNS and spread over
    replicas added since (the internal services; never the gateway, whose Track
    streams are long-lived)."""
    options: list[tuple[str, Any]] = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                                      ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                                      ("grpc.so_reuseport", 0)]
    if max_connection_age_s is not None:
        options += [("grpc.max_connection_age_ms", int(max_connection_age_s * 1000)),
                    ("grpc.max_connection_age_grace_ms", 10_000)]
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers), interceptors=list(interceptors),
        options=options)
    add_servicers(server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    names = [*service_names, health.SERVICE_NAME, reflection.SERVICE_NAME]
    reflection.enable_server_reflection(names, server)
    creds = server_credentials(tls_cert, tls_key)
    address = f"{bind}:{port}"
    bound = (server.add_secure_port(address, creds) if creds is not None
             else server.add_insecure_port(address))
    if bound == 0:
        raise OSError(f"cannot listen on {address}")
    server.start()
    out = Server(server, health_servicer, bound, service_names)
    out.set_serving(True)
    return out


def channel(target: str, tls: bool = False, ca: Path | None = None) -> grpc.Channel:
    """A client channel to an internal service (TLS with ``ca`` when ``tls``). It
    reconnects within a second of a restarted service coming back (gRPC's default
    backoff grows to two minutes). Calls are balanced round-robin over every
    address the target resolves to (a headless Kubernetes Service's pods with a
    ``dns:///`` target; one address otherwise)."""
    options = [("grpc.lb_policy_name", "round_robin"),
               ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
               ("grpc.initial_reconnect_backoff_ms", 200),
               ("grpc.min_reconnect_backoff_ms", 200),
               ("grpc.max_reconnect_backoff_ms", 1000)]
    if tls:
        creds = grpc.ssl_channel_credentials(Path(ca).read_bytes() if ca else None)
        return grpc.secure_channel(target, creds, options=options)
    return grpc.insecure_channel(target, options=options)
