"""Real processes for integration tests: redis-server and the services, on loopback,
on free ports; each stopped by the test that started it.

``ServiceProcess`` runs ``python -m services.<name>`` with the environment given
(``BREATHVL_*`` settings) and waits until its gRPC health check (or an HTTP URL)
answers.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


_FIRST_PORT = 20000  # browsers refuse some ports below (Chromium: 6000, 10080, ...)
_LAST_PORT = 32767  # below Linux's ephemeral ports, which bind(0) and clients get
_cursor = 0


def free_port() -> int:
    """A port on 127.0.0.1 that is free now, for a server a test is about to start.

    Under pytest-xdist (``make test`` runs two processes) each worker draws, in turn,
    from its own share of 20000-32767, so two workers never hand out the same port
    between this check and the server's bind; without xdist the OS picks one."""
    global _cursor
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if not worker.startswith("gw"):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])
    count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    share = (_LAST_PORT - _FIRST_PORT + 1) // count
    first = _FIRST_PORT + int(worker[2:]) % count * share
    for _ in range(share):
        port = first + _cursor % share
        _cursor += 1
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in {first}-{first + share - 1}")


def redis_binary() -> str:
    path = shutil.which("redis-server")
    if path is None:
        pytest.fail("redis-server is not installed: run `make setup` (it installs the "
                    "Debian package redis-server)")
    return path


class RedisServer:
    """A throw-away redis-server on 127.0.0.1 with its data in ``workdir``; with
    ``aof`` it keeps an append-only file there (as ``make up``), so that it can be
    killed and started again on the same port with its data."""

    def __init__(self, workdir: Path, port: int | None = None, aof: bool = False) -> None:
        self.port = port or free_port()
        self.workdir = workdir
        self.aof = aof
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [redis_binary(), "--bind", "127.0.0.1", "--port", str(self.port),
             "--dir", str(self.workdir), "--save", "",
             "--appendonly", "yes" if self.aof else "no", "--protected-mode", "yes"],
            stdout=(self.workdir / "redis.log").open("ab"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return self
            except OSError:
                time.sleep(0.05)
        raise RuntimeError(f"redis-server did not start on port {self.port}")

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


@contextmanager
def redis_server(workdir: Path) -> Iterator[RedisServer]:
    server = RedisServer(workdir).start()
    try:
        yield server
    finally:
        server.stop()


def wait_grpc_healthy(target: str, timeout: float = 60.0, service: str = "") -> None:
    from services.common.healthcheck import check_grpc

    host, port = target.rsplit(":", 1)
    deadline = time.monotonic() + timeout
    last = ""
    while time.monotonic() < deadline:
        serving, last = check_grpc(host, int(port), service, timeout=1.0)
        if serving:
            return
        time.sleep(0.1)
    raise RuntimeError(f"{target} not healthy after {timeout} s (last: {last})")


class ServiceProcess:
    """``python -m services.<name>`` with ``env`` (added to the current environment)."""

    def __init__(self, name: str, env: dict[str, str], logdir: Path,
                 grpc_target: str | None = None, http_url: str | None = None) -> None:
        self.name = name
        self.env = env
        self.logdir = logdir
        self.grpc_target = grpc_target
        self.http_url = http_url
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def log(self) -> Path:
        return self.logdir / f"{self.name}.log"

    def start(self, timeout: float = 90.0) -> ServiceProcess:
        self.logdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, **self.env, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", f"services.{self.name}"], cwd=REPO,
                                     env=env, stdout=self.log.open("ab"),
                                     stderr=subprocess.STDOUT)
        try:
            if self.grpc_target is not None:
                wait_grpc_healthy(self.grpc_target, timeout)
            if self.http_url is not None:
                wait_http_ok(self.http_url, timeout)
        except RuntimeError as e:
            self.stop()
            raise RuntimeError(f"{self.name} did not start: {e}\n--- log ---\n"
                               f"{self.log.read_text()[-3000:]}") from None
        if self.proc.poll() is not None:
            raise RuntimeError(f"{self.name} exited: {self.log.read_text()[-3000:]}")
        return self

    def stop(self, timeout: float = 15.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def wait_http_ok(url: str, timeout: float = 60.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    last = ""
    while time.monotonic() < deadline:
        try:
            r = httpx.get(url, timeout=1.0)
            if r.status_code == 200:
                return
            last = f"HTTP {r.status_code}: {r.text[:200]}"
        except httpx.HTTPError as e:
            last = str(e)
        time.sleep(0.2)
    raise RuntimeError(f"{url} not OK after {timeout} s (last: {last})")
