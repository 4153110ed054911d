"""The whole stack as local processes for integration tests: redis-server, the
perception, registration and vlm services and the gateway, on loopback and free
ports, with a known API token. Each service can be stopped and started again."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import redis

from breathvl.airway.io import load_map
from services.common.maps import MapStore
from tests.stack.processes import RedisServer, ServiceProcess, free_port

TOKEN = "integration-test-token-0123456789"


@dataclass
class Stack:
    workdir: Path
    redis: RedisServer
    ports: dict[str, int]
    services: dict[str, ServiceProcess] = field(default_factory=dict)

    @property
    def gateway(self) -> str:
        return f"127.0.0.1:{self.ports['grpc']}"

    @property
    def rest(self) -> str:
        return f"http://127.0.0.1:{self.ports['rest']}"

    def put_case_map(self, patient_id: str, case: Path) -> int:
        """Store a case folder's airway map for ``patient_id`` in the stack's Redis;
        the version stored."""
        amap = load_map(case / "airway.ply", case / "centerline.json")
        return MapStore(redis.Redis.from_url(self.redis.url)).put(
            patient_id, amap, "mesh+centerline").version

    def env(self) -> dict[str, str]:
        p = self.ports
        return {
            "BREATHVL_REDIS_URL": self.redis.url, "BREATHVL_BIND": "127.0.0.1",
            "BREATHVL_PERCEPTION_PORT": str(p["perception"]),
            "BREATHVL_REGISTRATION_PORT": str(p["registration"]),
            "BREATHVL_VLM_PORT": str(p["vlm"]),
            "BREATHVL_GRPC_PORT": str(p["grpc"]), "BREATHVL_REST_PORT": str(p["rest"]),
            "BREATHVL_PERCEPTION_TARGET": f"127.0.0.1:{p['perception']}",
            "BREATHVL_REGISTRATION_TARGET": f"127.0.0.1:{p['registration']}",
            "BREATHVL_VLM_TARGET": f"127.0.0.1:{p['vlm']}",
            "BREATHVL_API_TOKEN": TOKEN, "BREATHVL_DATA_DIR": str(self.workdir / "data"),
            "BREATHVL_STAGE_TIMEOUT_S": "20", "BREATHVL_LOG_LEVEL": "INFO",
            # the first proposal builds the patient's atlas: on a loaded test machine
            # (make test runs two test processes) that can pass the deployed 10 s,
            # and a proposal missed by its deadline changes the poses tests compare
            "BREATHVL_SEMANTIC_TIMEOUT_S": "60",
        }

    def service(self, name: str) -> ServiceProcess:
        if name not in self.services:
            grpc_target = {"perception": "perception", "registration": "registration",
                           "vlm": "vlm", "gateway": "grpc"}.get(name)
            self.services[name] = ServiceProcess(
                name, self.env(), self.workdir / "logs",
                grpc_target=f"127.0.0.1:{self.ports[grpc_target]}" if grpc_target else None,
                http_url=f"{self.rest}/healthz" if name == "gateway" else None)
        return self.services[name]

    def start(self, *names: str) -> None:
        for n in names:
            self.service(n).start()

    def stop(self) -> None:
        for s in self.services.values():
            s.stop()
        self.redis.stop()


def start_stack(workdir: Path, names: tuple[str, ...] = ("perception", "registration", "vlm",
                                                          "gateway")) -> Stack:
    redis = RedisServer(workdir / "redis").start()
    ports = {n: free_port() for n in ("perception", "registration", "vlm", "grpc", "rest")}
    stack = Stack(workdir, redis, ports)
    try:
        stack.start(*names)
    except Exception:
        stack.stop()
        raise
    return stack


@contextmanager
def running_stack(workdir: Path, maps: dict[str, Path]) -> Iterator[Stack]:
    """The whole stack (:func:`start_stack`) with each case folder's map stored for
    its patient id (``maps``: patient id -> case folder); stopped at exit."""
    s = start_stack(workdir)
    try:
        for patient_id, case in maps.items():
            s.put_case_map(patient_id, case)
        yield s
    finally:
        s.stop()
