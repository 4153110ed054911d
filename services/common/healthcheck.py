"""A container health probe: ``python -m services.common.healthcheck PORT``.

Exits 0 when the gRPC health service on ``HOST:PORT`` (default host 127.0.0.1)
answers SERVING for ``--service`` (default ``""``, the whole server), 1 otherwise
(not serving, unreachable, timed out), printing one line saying why. The server
speaks TLS when ``BREATHVL_TLS_CERT`` is set (the container's own settings); the
probe then verifies it against ``BREATHVL_TLS_CA`` (or the server's certificate
itself when no CA is set) and checks the name ``--server-name``, when given.

``--rq-worker`` instead checks that an RQ worker of this host (the container) is
registered in Redis (``BREATHVL_REDIS_URL``) and its process is alive: the worker
has no port to probe.

Used by ``docker-compose.yml``'s health checks; needs nothing but the image.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from services.common.settings import CommonSettings


def serving_status(channel: Any, service: str = "", timeout: float = 3.0
                   ) -> tuple[bool, str]:
    """(SERVING?, status name) of the standard health check over ``channel``; raises
    grpc.RpcError when the server does not answer."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    res = health_pb2_grpc.HealthStub(channel).Check(
        health_pb2.HealthCheckRequest(service=service), timeout=timeout)
    return (res.status == health_pb2.HealthCheckResponse.SERVING,
            health_pb2.HealthCheckResponse.ServingStatus.Name(res.status))


def check_grpc(host: str, port: int, service: str = "", timeout: float = 3.0,
               tls_cert: str | Path | None = None, tls_ca: str | Path | None = None,
               server_name: str | None = None) -> tuple[bool, str]:
    """(serving, why) of the gRPC health check on ``host:port``: over TLS when the
    server's ``tls_cert`` is given, verified against ``tls_ca`` (or that
    certificate itself when no CA is given); raises OSError for an unreadable file."""
    import grpc

    target = f"{host}:{port}"
    if tls_cert:
        ca = tls_ca or tls_cert
        options = [("grpc.ssl_target_name_override", server_name)] if server_name else []
        creds = grpc.ssl_channel_credentials(Path(ca).read_bytes())
        channel = grpc.secure_channel(target, creds, options=options)
    else:
        channel = grpc.insecure_channel(target)
    with channel:
        try:
            serving, status = serving_status(channel, service, timeout)
        except grpc.RpcError as e:
            return False, f"{target}: {e.code().name}: {e.details()}"
    return serving, f"{target}: {status}"


def check_rq_worker(redis_url: str) -> tuple[bool, str]:
    """(alive, why): an RQ worker registered from this host, in the Redis at
    ``redis_url``, whose process is alive (:func:`worker_is_alive`)."""
    import redis
    from rq import Worker

    host = socket.gethostname()
    try:
        conn = redis.Redis.from_url(redis_url, socket_timeout=3, socket_connect_timeout=3)
        workers = Worker.all(connection=conn)
    except redis.RedisError as e:
        return False, f"redis: {e}"
    for w in workers:
        if w.hostname == host and worker_is_alive(w, host):
            return True, f"worker {w.name} (pid {w.pid}) is {w.state}"
    return False, f"no live RQ worker of host {host} registered ({len(workers)} in all)"


def check_job_workers(connection: Any, queue: str | None = None) -> tuple[bool, str]:
    """(any alive, why): whether an RQ worker on ``queue`` (default the QA job queue)
    is registered in Redis (``connection``) and alive (:func:`worker_is_alive`);
    raises redis.RedisError when Redis does not answer."""
    from rq import Worker

    from services.common.jobs import QUEUE_NAME

    name = queue or QUEUE_NAME
    workers = [w for w in Worker.all(connection=connection) if name in w.queue_names()]
    host = socket.gethostname()
    alive = [w for w in workers if worker_is_alive(w, host)]
    if alive:
        return True, f"{len(alive)} worker{'s' if len(alive) != 1 else ''} on queue {name}"
    dead = f" ({len(workers)} registered, none alive)" if workers else ""
    return False, f"no live worker on queue {name}{dead}: jobs wait until one starts"


def worker_is_alive(worker: Any, host: str | None = None) -> bool:
    """Whether a worker registered in Redis (an ``rq.Worker`` of ``Worker.all``: its
    registration has not expired) still runs. Seen from the worker's own host
    (``host``, default this one) its process must be alive and not a newer process
    that reused its pid (started after the worker registered); from another host the
    live registration is all there is to go by."""
    if worker.hostname != (host or socket.gethostname()):
        return True
    pid = worker.pid
    if pid is None or not _alive(pid):
        return False
    started = _process_start_time(pid)
    birth = worker.birth_date.timestamp() if worker.birth_date is not None else None
    return started is None or birth is None or started <= birth + 1.0


def _process_start_time(pid: int) -> float | None:
    """Unix time ``pid`` started (from /proc; None where there is no /proc), +-1 s."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        ticks = int(stat.rsplit(")", 1)[1].split()[19])  # field 22, starttime
        btime = next(int(line.split()[1]) for line in Path("/proc/stat").read_text()
                     .splitlines() if line.startswith("btime "))
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    return btime + ticks / os.sysconf("SC_CLK_TCK")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.common.healthcheck",
                                description="Exit 0 when the local gRPC server is SERVING.")
    p.add_argument("port", type=int, nargs="?", help="gRPC port")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--service", default="", help="service name ('' = the whole server)")
    p.add_argument("--timeout", type=float, default=3.0, help="s")
    p.add_argument("--server-name", default=None, help="TLS name to verify")
    p.add_argument("--rq-worker", action="store_true",
                   help="check this host's RQ worker instead of a gRPC port")
    args = p.parse_args(argv)
    settings = CommonSettings()  # the container's own settings
    try:
        if args.rq_worker:
            ok, why = check_rq_worker(settings.redis_url)
        elif args.port is None:
            p.error("give a PORT (or --rq-worker)")
        else:
            ok, why = check_grpc(args.host, args.port, args.service, args.timeout,
                                 settings.tls_cert, settings.tls_ca, args.server_name)
    except OSError as e:  # an unreadable TLS file
        ok, why = False, str(e)
    print(("healthy: " if ok else "unhealthy: ") + why)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
