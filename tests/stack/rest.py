"""The gateway's REST app in process (FastAPI's TestClient) for the REST API tests
(tests/integration/test_rest_api.py, test_rest_api_jobs.py): its settings, with
nothing listening at the services' targets, and a map upload."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from services.gateway.settings import GatewaySettings
from tests.stack.processes import free_port

TOKEN = "x" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MB = 1024 * 1024


def make_settings(redis_url: str, data_dir: Path, **kw: Any) -> GatewaySettings:
    closed = [f"127.0.0.1:{free_port()}" for _ in range(3)]  # nothing listens there
    base: dict[str, Any] = dict(
        redis_url=redis_url, api_token=TOKEN, api_token_file=None, data_dir=data_dir,
        perception_target=closed[0], registration_target=closed[1], vlm_target=closed[2])
    return GatewaySettings(**(base | kw))


def upload(client: TestClient, pid: str, mesh: Path, centerline: Path,
           mesh_name: str | None = None) -> Any:
    with mesh.open("rb") as m, centerline.open("rb") as c:
        return client.post(f"/v1/patients/{pid}/map", headers=AUTH, files={
            "mesh": (mesh_name or mesh.name, m), "centerline": ("centerline.json", c)})



def poll_job(client: TestClient, url: str, headers: dict[str, str], timeout: float,
             every: float) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """GET ``url`` every ``every`` s until its ``status`` is finished or failed; the
    last status and every one seen. AssertionError after ``timeout`` s."""
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = client.get(url, headers=headers)
        assert r.status_code == 200, r.text
        seen.append(r.json())
        if seen[-1]["status"] in ("finished", "failed"):
            return seen[-1], seen
        time.sleep(every)
    raise AssertionError(f"{url} not done after {timeout} s: {seen[-1] if seen else None}")
