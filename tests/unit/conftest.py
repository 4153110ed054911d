"""Fixtures of the unit tests that need an in-process gRPC server."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent import futures
from typing import Any

import grpc
import pytest

from breathvl_wire.v1 import tracking_pb2_grpc


@pytest.fixture
def tracker_server() -> Iterator[Any]:
    """Start a Tracker servicer on a free loopback port; returns its target. Stopped
    after the test."""
    servers: list[grpc.Server] = []

    def start(servicer: tracking_pb2_grpc.TrackerServicer) -> str:
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        tracking_pb2_grpc.add_TrackerServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return f"127.0.0.1:{port}"

    yield start
    for s in servers:
        s.stop(0).wait()
