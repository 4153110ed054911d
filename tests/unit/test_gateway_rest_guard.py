"""The REST app's guards without Redis: token, upload size limit, job ids, progress.

The app is built against a Redis URL nothing listens on; none of these requests gets
as far as Redis (the guard or the body parser answers first).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from services.common.auth import MissingToken
from services.common.jobs import JobPaths, is_job_id
from services.gateway.rest import create_app
from services.gateway.settings import GatewaySettings
from services.worker.jobs import ProgressRecorder

TOKEN = "t" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MB = 1024 * 1024


def settings(tmp_path: Path, **kw: Any) -> GatewaySettings:
    base: dict[str, Any] = {"redis_url": "redis://127.0.0.1:9/0", "api_token": TOKEN,
                            "api_token_file": None, "data_dir": tmp_path / "data"}
    return GatewaySettings(**(base | kw))


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(settings(tmp_path, max_upload_mb=1))) as c:
        yield c


def multipart(fields: dict[str, tuple[str, bytes]], boundary: str = "b0undary") -> bytes:
    out = b""
    for name, (filename, data) in fields.items():
        out += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; "
                f"filename=\"{filename}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
                ).encode() + data + b"\r\n"
    return out + f"--{boundary}--\r\n".encode()


def test_the_gateway_refuses_to_start_without_a_token(tmp_path: Path) -> None:
    with pytest.raises(MissingToken, match="BREATHVL_API_TOKEN"):
        create_app(settings(tmp_path, api_token=None))


def test_v1_routes_answer_401_with_www_authenticate_without_the_right_token(
        client: TestClient) -> None:
    for headers in ({}, {"Authorization": "Bearer wrong-token-wrong-token"},
                    {"Authorization": TOKEN}):
        r = client.get("/v1/patients", headers=headers)
        assert r.status_code == 401
        assert r.headers["www-authenticate"] == "Bearer"
        assert "Authorization: Bearer" in r.json()["detail"]
    # refused before the body is read: an oversize upload without a token is a 401
    r = client.post("/v1/patients/P1/map", content=b"x" * (2 * MB),
                    headers={"Content-Type": "multipart/form-data; boundary=b0undary"})
    assert r.status_code == 401


def test_health_and_metrics_need_no_token(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "alive"}
    r = client.get("/metrics")
    assert r.status_code == 200
    assert 'breathvl_http_requests_total{method="GET",route="/healthz",service="gateway",' \
           'status="200"}' in r.text
    assert client.get("/openapi.json").status_code == 200


def test_a_declared_length_over_the_limit_is_413_at_once(client: TestClient) -> None:
    body = multipart({"blob": ("map.bin", b"\0" * (2 * MB))})
    r = client.post("/v1/patients/P1/map", content=body, headers={
        **AUTH, "Content-Type": "multipart/form-data; boundary=b0undary"})
    assert r.status_code == 413
    assert "1 MB" in r.json()["detail"] and "BREATHVL_MAX_UPLOAD_MB" in r.json()["detail"]


def test_a_streamed_body_without_length_is_counted_and_cut_at_the_limit(
        client: TestClient) -> None:
    body = multipart({"video": ("video.mp4", b"\0" * (2 * MB)),
                      "camera": ("camera.json", b"{}")})
    chunks = [body[i:i + 64 * 1024] for i in range(0, len(body), 64 * 1024)]
    r = client.post("/v1/jobs", content=iter(chunks), headers={
        **AUTH, "Content-Type": "multipart/form-data; boundary=b0undary"})
    assert r.status_code == 413
    assert "1 MB" in r.json()["detail"]


def test_a_malformed_content_length_is_400(client: TestClient) -> None:
    r = client.post("/v1/jobs", content=b"abc", headers={**AUTH, "Content-Length": "12x"})
    assert r.status_code == 400


def test_job_ids_are_32_hex_digits_and_never_a_path(tmp_path: Path) -> None:
    assert is_job_id("0123456789abcdef0123456789abcdef")
    for bad in ("..", "../etc", "0123456789ABCDEF0123456789ABCDEF", "abc", "",
                "0123456789abcdef0123456789abcdef/..", "0123456789abcdef0123456789abcde\n"):
        assert not is_job_id(bad)
        with pytest.raises(ValueError):
            JobPaths.of(tmp_path, bad)
    p = JobPaths.of(tmp_path, "0" * 32)
    assert p.case == tmp_path / "jobs" / ("0" * 32) / "case"
    assert p.results == tmp_path / "jobs" / ("0" * 32) / "results"


class FakeJob:
    def __init__(self) -> None:
        self.meta: dict[str, Any] = {}
        self.saved: list[tuple[int, int]] = []

    def save_meta(self) -> None:
        self.saved.append((self.meta["frames_done"], self.meta["frames_total"]))


def test_progress_is_saved_on_the_first_every_tenth_and_the_last_frame() -> None:
    job = FakeJob()
    rec = ProgressRecorder(job, every=10)
    for done in range(1, 26):
        rec(done, 25)
    assert job.saved == [(1, 25), (10, 25), (20, 25), (25, 25)]
    rec.finish(25)
    assert job.meta == {"frames_done": 25, "frames_total": 25}
    ProgressRecorder(None)(1, 1)  # outside a worker: nothing to save, no error
