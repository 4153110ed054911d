"""The gateway's REST API against a real redis-server, in process (TestClient): the
token, patients and their maps (upload, download, versions, delete, the checks of an
upload), the upload limit, Redis down, readiness and metrics. Jobs, and the map
caches a real worker builds, are in test_rest_api_jobs.py.

Map tests use the small Y airway of tests/conftest.py (``y_files``,
tests/integration/conftest.py). Patient ids are unique per test, so the tests share
one Redis (tests/conftest.py's ``redis_url``, one per module) without flushing it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import trimesh
from fastapi.testclient import TestClient

from breathvl.airway.io import map_from_blob, read_mesh, write_mesh
from services.common.grpc_server import start_server
from services.gateway.rest import create_app
from tests.stack.processes import free_port
from tests.stack.rest import AUTH, MB, make_settings, upload


# ---- fixtures ------------------------------------------------------------------------
# ---- patients --------------------------------------------------------------------------
def test_every_v1_route_needs_the_token(client: TestClient, pid: str) -> None:
    for method, url in (("GET", "/v1/patients"), ("GET", f"/v1/patients/{pid}"),
                        ("GET", f"/v1/patients/{pid}/map"), ("DELETE", f"/v1/patients/{pid}"),
                        ("POST", f"/v1/patients/{pid}/map"), ("POST", f"/v1/patients/{pid}/ct"),
                        ("GET", f"/v1/patients/{pid}/ct/{'0' * 32}"), ("POST", "/v1/jobs"),
                        ("GET", f"/v1/jobs/{'0' * 32}"),
                        ("GET", f"/v1/jobs/{'0' * 32}/results/poses.tum")):
        for headers in ({}, {"Authorization": "Bearer not-the-token-not-the-token"}):
            r = client.request(method, url, headers=headers)
            assert r.status_code == 401, (method, url)
            assert r.headers["www-authenticate"] == "Bearer"
    assert client.get("/v1/patients", headers=AUTH).status_code == 200


def test_an_uploaded_map_is_stored_listed_and_versioned(client: TestClient, pid: str,
                                                        y_files: tuple[Path, Path]) -> None:
    r = upload(client, pid, *y_files)
    assert r.status_code == 201, r.text
    info = r.json()
    assert info["patient_id"] == pid and info["version"] == 1
    assert info["branches"] == 3 and info["orientation"] == "LPS"
    assert info["source"] == "mesh+centerline" and info["triangles"] > 1000
    assert r.headers["location"] == f"/v1/patients/{pid}/map?version=1"
    listed = {p["patient_id"]: p for p in client.get("/v1/patients", headers=AUTH).json()[
        "patients"]}
    assert listed[pid]["version"] == 1

    r = upload(client, pid, *y_files)
    assert r.status_code == 201 and r.json()["version"] == 2
    r = client.get(f"/v1/patients/{pid}", headers=AUTH)
    assert r.status_code == 200
    doc = r.json()
    assert doc["latest_version"] == 2 and [v["version"] for v in doc["versions"]] == [1, 2]
    listed = {p["patient_id"]: p for p in client.get("/v1/patients", headers=AUTH).json()[
        "patients"]}
    assert listed[pid]["version"] == 2


def test_the_downloaded_blob_is_the_uploaded_map(client: TestClient, pid: str,
                                                 y_files: tuple[Path, Path]) -> None:
    info = upload(client, pid, *y_files).json()
    r = client.get(f"/v1/patients/{pid}/map", headers=AUTH)
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/octet-stream"
    assert r.headers["x-map-version"] == "1"
    assert hashlib.sha256(r.content).hexdigest() == info["sha256"] == r.headers["x-map-sha256"]
    assert len(r.content) == info["size_bytes"]
    amap = map_from_blob(r.content)
    mesh = read_mesh(y_files[0])
    np.testing.assert_array_equal(amap.mesh.faces, mesh.faces)
    np.testing.assert_allclose(amap.mesh.vertices, mesh.vertices, rtol=0, atol=1e-6)
    assert [b.name for b in amap.tree] == ["Trachea", "RMB", "LMB"]

    # the blob uploads as a map of its own; versions are addressed one by one
    other = f"{pid}-copy"
    r2 = client.post(f"/v1/patients/{other}/map", headers=AUTH,
                     files={"blob": ("map.bvlmap", r.content)})
    assert r2.status_code == 201, r2.text
    assert r2.json()["source"] == "blob" and r2.json()["triangles"] == info["triangles"]
    upload(client, pid, *y_files)
    assert client.get(f"/v1/patients/{pid}/map?version=1", headers=AUTH).headers[
        "x-map-version"] == "1"
    assert client.get(f"/v1/patients/{pid}/map", headers=AUTH).headers["x-map-version"] == "2"
    r = client.get(f"/v1/patients/{pid}/map?version=7", headers=AUTH)
    assert r.status_code == 404 and "version 7" in r.json()["detail"]


def test_an_invalid_map_is_422_with_its_problems_and_nothing_is_stored(
        client: TestClient, pid: str, y_files: tuple[Path, Path], tmp_path: Path,
        small_mesh: trimesh.Trimesh) -> None:
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"ply\nformat binary_little_endian 1.0\n\x00\x13garbage" * 10)
    holed = small_mesh.copy()
    holed.update_faces(np.arange(len(holed.faces)) >= 40)  # 40 triangles cut out
    holed_path = tmp_path / "holed.stl"
    write_mesh(holed_path, holed)
    bad_centerline = tmp_path / "bad.json"
    bad_centerline.write_text(json.dumps({"version": 1, "units": "mm", "branches": [
        {"name": "Trachea", "parent": None, "children": [], "generation": 0,
         "points": [[0, 0, 0]], "radii": [1.0]}]}))
    cases = [
        (garbage, y_files[1], "mesh.ply: cannot read mesh"),
        (holed_path, y_files[1], "open edge"),
        (y_files[0], bad_centerline, "points"),
    ]
    for mesh, centerline, expected in cases:
        r = upload(client, pid, mesh, centerline)
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert "nothing was stored" in detail["message"]
        assert detail["problems"] and all(isinstance(p, str) for p in detail["problems"])
        assert any(expected in p for p in detail["problems"]), detail["problems"]
        assert not any("/tmp" in p or "breathvl-map-" in p for p in detail["problems"])
    r = client.post(f"/v1/patients/{pid}/map", headers=AUTH,
                    files={"blob": ("map.bvlmap", b"not a blob")})
    assert r.status_code == 422 and "magic" in r.json()["detail"]["problems"][0]
    assert client.get(f"/v1/patients/{pid}", headers=AUTH).status_code == 404
    assert pid not in [p["patient_id"] for p in client.get(
        "/v1/patients", headers=AUTH).json()["patients"]]


def test_an_upload_needs_mesh_and_centerline_or_a_blob(client: TestClient, pid: str,
                                                       y_files: tuple[Path, Path]) -> None:
    mesh, centerline = y_files
    r = client.post(f"/v1/patients/{pid}/map", headers=AUTH,
                    files={"mesh": ("airway.ply", mesh.read_bytes())})
    assert r.status_code == 422 and "centerline" in r.json()["detail"]["problems"][0]
    r = client.post(f"/v1/patients/{pid}/map", headers=AUTH, files={
        "blob": ("m", b"x"), "mesh": ("airway.ply", mesh.read_bytes())})
    assert r.status_code == 422 and "not both" in r.json()["detail"]["problems"][0]
    r = upload(client, pid, mesh, centerline, mesh_name="airway.txt")
    assert r.status_code == 422 and "unsupported format '.txt'" in r.json()["detail"][
        "problems"][0]
    r = client.post(f"/v1/patients/{pid}/map", headers=AUTH, files={
        "mesh": ("airway.ply", mesh.read_bytes()), "centerline": ("c.json", b"\xff\xfe\x00")})
    assert r.status_code == 422 and "UTF-8" in r.json()["detail"]["problems"][0]
    assert client.get(f"/v1/patients/{pid}", headers=AUTH).status_code == 404


def test_a_bad_patient_id_is_422_naming_the_pattern(client: TestClient,
                                                    y_files: tuple[Path, Path]) -> None:
    for bad in ("bad.id", "-leading-dash", "x" * 65, "%2e%2e", "a%20b"):
        r = upload(client, bad, *y_files)
        assert r.status_code == 422, (bad, r.text)
        assert "invalid patient id" in r.json()["detail"]
        assert client.get(f"/v1/patients/{bad}", headers=AUTH).status_code == 422
        assert client.delete(f"/v1/patients/{bad}", headers=AUTH).status_code == 422


def test_an_unknown_patient_is_404_naming_the_problem(client: TestClient, pid: str) -> None:
    for method, url in (("GET", f"/v1/patients/{pid}"), ("GET", f"/v1/patients/{pid}/map"),
                        ("DELETE", f"/v1/patients/{pid}")):
        r = client.request(method, url, headers=AUTH)
        assert r.status_code == 404
        assert "no airway map is stored" in r.json()["detail"]
        assert pid not in r.json()["detail"]


def test_delete_removes_every_version_and_versions_keep_growing(
        client: TestClient, pid: str, y_files: tuple[Path, Path]) -> None:
    upload(client, pid, *y_files)
    upload(client, pid, *y_files)
    r = client.delete(f"/v1/patients/{pid}", headers=AUTH)
    assert r.status_code == 204 and r.content == b""
    assert client.get(f"/v1/patients/{pid}", headers=AUTH).status_code == 404
    assert client.get(f"/v1/patients/{pid}/map?version=1", headers=AUTH).status_code == 404
    assert pid not in [p["patient_id"] for p in client.get(
        "/v1/patients", headers=AUTH).json()["patients"]]
    assert upload(client, pid, *y_files).json()["version"] == 3


def test_an_upload_over_the_limit_is_413_and_stores_nothing(
        redis_url: str, data_dir: Path, pid: str, tmp_path: Path) -> None:
    app = create_app(make_settings(redis_url, data_dir, max_upload_mb=1))
    big = tmp_path / "big.ply"
    big.write_bytes(b"\0" * (2 * MB))
    with TestClient(app) as c:
        with big.open("rb") as m:
            r = c.post(f"/v1/patients/{pid}/map", headers=AUTH, files={
                "mesh": ("big.ply", m), "centerline": ("centerline.json", b"{}")})
        assert r.status_code == 413
        assert "limited to 1 MB" in r.json()["detail"]
        assert c.get(f"/v1/patients/{pid}", headers=AUTH).status_code == 404


def test_redis_down_is_503_not_500(data_dir: Path) -> None:
    settings = make_settings(f"redis://127.0.0.1:{free_port()}/0", data_dir)
    with TestClient(create_app(settings)) as c:
        r = c.get("/v1/patients", headers=AUTH)
        assert r.status_code == 503 and "Redis" in r.json()["detail"]
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["redis"].startswith("unreachable")


def test_readyz_names_each_dependency_and_turns_ready_when_all_answer(
        redis_url: str, data_dir: Path) -> None:
    with TestClient(create_app(make_settings(redis_url, data_dir))) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        doc = r.json()
        assert doc["status"] == "not ready" and doc["checks"]["redis"] == "ok"
        for name in ("perception", "registration", "vlm"):
            assert doc["checks"][name].startswith("unreachable"), doc
        assert c.get("/healthz").json() == {"status": "alive"}
    server = start_server("127.0.0.1", 0, lambda s: None, [])
    try:
        target = f"127.0.0.1:{server.port}"
        settings = make_settings(redis_url, data_dir, perception_target=target,
                                 registration_target=target, vlm_target=target)
        with TestClient(create_app(settings)) as c:
            r = c.get("/readyz")
            assert r.status_code == 200, r.text
            doc = r.json()
            assert {k: doc[k] for k in ("status", "checks")} == {"status": "ready", "checks": {
                "redis": "ok", "perception": "ok", "registration": "ok", "vlm": "ok"}}
            assert doc["jobs"].startswith("unavailable: no live worker")  # none runs here
            server.set_serving(False)
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["checks"]["vlm"] == "not serving (NOT_SERVING)"
    finally:
        server.stop(0)

def test_metrics_count_requests_by_route_template_never_by_patient(
        client: TestClient, pid: str) -> None:
    client.get(f"/v1/patients/{pid}", headers=AUTH)
    text = client.get("/metrics").text
    assert 'route="/v1/patients/{patient_id}"' in text
    assert pid not in text
    assert "breathvl_jobs_queued" in text

