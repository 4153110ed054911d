"""The gateway's REST API against a real redis-server, in process (TestClient), with
a real worker (``python -m services.worker``) as a subprocess: the map caches the
worker builds after an upload, and jobs (``POST /v1/jobs``: a job's run, status and
results, failures, and the checks of a submission). Patients, maps, readiness and
metrics are in test_rest_api.py.

Jobs use one phantom case (seed 11, 20 frames, no degradations) generated for the
module; the checks of camera.json's matrix and optics the small Y airway
(``y_files``). Patient ids are unique per test, so the tests share one Redis
(tests/conftest.py's ``redis_url``) without flushing it under the worker.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient
from rq import Queue

from breathvl.io.tum import read_tum
from breathvl.sim.case import CaseSettings, generate_case
from breathvl.tracking.run import TrackOptions, track_case
from services.common.healthcheck import check_job_workers
from services.common.jobs import JOB_FUNCTION, QUEUE_NAME, JobPaths
from services.common.map_caches import CACHE_QUEUE
from services.gateway.rest import create_app
from tests.stack.processes import ServiceProcess
from tests.stack.rest import AUTH, MB, make_settings, poll_job, upload

FRAMES = 20


# ---- fixtures ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def phantom_case(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rest_case")
    generate_case(out, CaseSettings(seed=11, frames=FRAMES, degradations="none"))
    return out


@pytest.fixture(scope="module")
def worker(redis_url: str, data_dir: Path,
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = ServiceProcess("worker", env={"BREATHVL_REDIS_URL": redis_url,
                                         "BREATHVL_DATA_DIR": str(data_dir)},
                          logdir=tmp_path_factory.mktemp("logs")).start()
    try:
        yield proc
    finally:
        proc.stop()


def submit(client: TestClient, pid: str, case: Path, gt: bool = True,
           **overrides: Any) -> Any:
    files: dict[str, Any] = {
        "video": ("video.mp4", (case / "video.mp4").read_bytes()),
        "camera": ("camera.json", (case / "camera.json").read_bytes())}
    if gt:
        files["poses_gt"] = ("poses_gt.tum", (case / "poses_gt.tum").read_bytes())
        files["labels"] = ("labels.jsonl", (case / "labels.jsonl").read_bytes())
    data = {"patient_id": pid}
    for k, v in overrides.items():
        if k in ("method", "map_version", "patient_id"):
            data[k] = str(v)
        elif v is None:
            files.pop(k, None)
        else:
            files[k] = (files.get(k, (k,))[0], v)
    return client.post("/v1/jobs", headers=AUTH, data=data, files=files)


def wait_for_job(client: TestClient, job_id: str, timeout: float = 300.0
                 ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Poll until finished or failed; returns the last status and every one seen."""
    return poll_job(client, f"/v1/jobs/{job_id}", AUTH, timeout, 0.25)


def job_folders(data_dir: Path) -> set[str]:
    jobs = data_dir / "jobs"
    return {p.name for p in jobs.iterdir()} if jobs.is_dir() else set()


# ---- map caches ------------------------------------------------------------------------
def test_a_maps_caches_are_queued_or_building_until_the_worker_has_built_them(
        client: TestClient, pid: str, y_files: tuple[Path, Path],
        worker: ServiceProcess) -> None:
    """GET .../map/caches: what ``breathvl-client patients upload`` waits for, so that
    a session opened after it gets proposals from its first frames. (The readiness
    test, in test_rest_api.py, checks the message of a stack with no worker; here the
    module's worker runs from this first test on.)"""
    conn = redis.Redis.from_url(worker.env["BREATHVL_REDIS_URL"])
    deadline = time.monotonic() + 120.0
    while not check_job_workers(conn, CACHE_QUEUE)[0]:  # the worker has registered
        assert time.monotonic() < deadline, "the worker never registered"
        time.sleep(0.2)
    version = upload(client, pid, *y_files).json()["version"]
    states = []
    deadline = time.monotonic() + 300.0
    while time.monotonic() < deadline:
        r = client.get(f"/v1/patients/{pid}/map/caches", headers=AUTH)
        assert r.status_code == 200, r.text
        states.append(r.json())
        if states[-1]["state"] not in ("queued", "building"):
            break
        time.sleep(0.2)
    assert states[-1] == {"patient_id": pid, "version": version, "state": "done"}, states
    assert {s["state"] for s in states} <= {"queued", "building", "done"}
    r = client.get(f"/v1/patients/{pid}/map/caches", headers=AUTH, params={"version": 99})
    assert r.status_code == 404
    r = client.get("/v1/patients/nobody-here/map/caches", headers=AUTH)
    assert r.status_code == 404


# ---- jobs ------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_job_runs_on_the_worker_and_equals_breathvl_track(
        client: TestClient, pid: str, phantom_case: Path, worker: ServiceProcess,
        redis_url: str, data_dir: Path, tmp_path: Path) -> None:
    assert upload(client, pid, phantom_case / "airway.ply",
                  phantom_case / "centerline.json").status_code == 201
    r = submit(client, pid, phantom_case)
    assert r.status_code == 202, r.text
    accepted = r.json()
    job_id = accepted["job_id"]
    assert accepted == {"job_id": job_id, "status": "queued", "patient_id": pid,
                        "method": "navigator", "map_version": 1, "frames_total": FRAMES}
    assert len(job_id) == 32
    case = JobPaths.of(data_dir, job_id).case
    assert {p.name for p in case.iterdir()} == {
        "video.mp4", "camera.json", "poses_gt.tum", "labels.jsonl", "airway.ply",
        "centerline.json"}
    # what `breathvl track` gives on the same files, while the worker runs
    direct = track_case(case, tmp_path / "direct", TrackOptions())  # the default method

    status, seen = wait_for_job(client, job_id)
    assert status["status"] == "finished", (status, worker.log.read_text()[-3000:])
    assert {s["status"] for s in seen} <= {"queued", "started", "finished"}
    assert status["progress"] == {"frames_done": FRAMES, "frames_total": FRAMES}
    assert status["retries"] == 0, "its worker never died"
    done = [s["progress"]["frames_done"] for s in seen]
    assert done == sorted(done) and all(0 <= d <= FRAMES for d in done)
    assert status["error"] is None and status["notes"] == []
    assert status["results"] == ["poses.tum", "frames.jsonl", "metrics.json", "track.json",
                                 "report.html"]
    assert status["started_at"] <= status["ended_at"]
    assert status["metrics"]["frames_evaluated"] == FRAMES
    assert direct.metrics is not None
    assert status["metrics"]["ate_trans_mm"] == pytest.approx(direct.metrics["ate_trans_mm"])
    # the default method (navigator) says how far each pose can be trusted: every frame
    # counted in a state, and the error per state in the metrics
    assert sum(status["tracking_states"].values()) == FRAMES
    assert set(status["metrics"]["by_tracking_state"]) <= {"tracking", "uncertain", "lost"}

    r = client.get(f"/v1/jobs/{job_id}/results/poses.tum", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    lines = [ln for ln in r.text.splitlines() if ln.strip() and not ln.startswith("#")]
    assert len(lines) == FRAMES
    got = tmp_path / "got.tum"
    got.write_text(r.text)
    _, poses = read_tum(got)
    _, expected = read_tum(tmp_path / "direct" / "poses.tum")
    for a, b in zip(poses, expected, strict=True):
        np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-6)
    metrics = client.get(f"/v1/jobs/{job_id}/results/metrics.json", headers=AUTH).json()
    assert np.isfinite(metrics["ate_trans_mm"])
    r = client.get(f"/v1/jobs/{job_id}/results/report.html", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "BREATH-VL report" in r.text and "data:image/png;base64," in r.text
    assert "default-src 'none'" in r.headers["content-security-policy"]
    frames = client.get(f"/v1/jobs/{job_id}/results/frames.jsonl", headers=AUTH).text
    assert len(frames.splitlines()) == FRAMES

    for name in ("case.json", "...", "camera.json", "poses.tum.bak",
                 "%2e%2e%2fcase%2fcamera.json", "..%5cmetrics.json"):
        assert client.get(f"/v1/jobs/{job_id}/results/{name}", headers=AUTH).status_code == 404

    # a gateway restart (a new app on the same Redis) still knows the job
    with TestClient(create_app(make_settings(redis_url, data_dir))) as again:
        r = again.get(f"/v1/jobs/{job_id}", headers=AUTH)
        assert r.status_code == 200 and r.json()["status"] == "finished"


@pytest.mark.slow
def test_a_job_without_ground_truth_has_poses_but_no_metrics(
        client: TestClient, pid: str, phantom_case: Path, worker: ServiceProcess) -> None:
    upload(client, pid, phantom_case / "airway.ply", phantom_case / "centerline.json")
    r = submit(client, pid, phantom_case, gt=False, method="fam")
    assert r.status_code == 202, r.text
    status, _ = wait_for_job(client, r.json()["job_id"])
    assert status["status"] == "finished" and status["method"] == "fam"
    assert status["results"] == ["poses.tum", "frames.jsonl", "track.json"]
    assert status["metrics"] is None
    assert "no ground truth" in status["notes"][0]
    r = client.get(f"/v1/jobs/{status['job_id']}/results/report.html", headers=AUTH)
    assert r.status_code == 404 and "did not produce" in r.json()["detail"]


@pytest.mark.slow
def test_a_failing_job_records_a_clear_error(client: TestClient, redis_url: str,
                                             data_dir: Path, phantom_case: Path,
                                             worker: ServiceProcess) -> None:
    import redis

    job_id = uuid.uuid4().hex
    case = JobPaths.of(data_dir, job_id).case
    case.mkdir(parents=True)
    (case / "camera.json").write_bytes((phantom_case / "camera.json").read_bytes())
    Queue(QUEUE_NAME, connection=redis.Redis.from_url(redis_url)).enqueue_call(
        JOB_FUNCTION, args=(job_id, "breath-vl"), job_id=job_id, timeout=60)
    status, _ = wait_for_job(client, job_id)
    assert status["status"] == "failed"
    assert "airway.ply" in status["error"] and "does not exist" in status["error"]
    assert str(data_dir) not in status["error"]
    assert status["results"] == []
    r = client.get(f"/v1/jobs/{job_id}/results/poses.tum", headers=AUTH)
    assert r.status_code == 404 and "failed" in r.json()["detail"]


@pytest.mark.slow
def test_bad_job_inputs_are_clear_4xx_and_leave_nothing_behind(
        client: TestClient, pid: str, phantom_case: Path, data_dir: Path) -> None:
    upload(client, pid, phantom_case / "airway.ply", phantom_case / "centerline.json")
    before = job_folders(data_dir)
    camera = json.loads((phantom_case / "camera.json").read_text())
    wrong_size = json.dumps({**camera, "width": camera["width"] + 8}).encode()
    first_pose = next(ln for ln in (phantom_case / "poses_gt.tum").read_bytes().splitlines(True)
                      if not ln.startswith(b"#"))
    checks: list[tuple[dict[str, Any], int, str]] = [
        ({"video": b"\x00\x00\x00\x18ftypmp42 this is not a video" * 50}, 422, "video"),
        ({"video": b""}, 422, "video"),
        ({"camera": b"{\"K\": 3}"}, 422, "camera"),
        ({"camera": b"\xff\xfe\xfd"}, 422, "UTF-8"),
        ({"camera": wrong_size}, 422, "camera.json says"),
        ({"method": "nonsense"}, 422, "unknown method"),
        ({"labels": None}, 422, "both poses_gt"),
        ({"poses_gt": b"0 1 2 3\n"}, 422, "poses_gt.tum:1"),
        ({"poses_gt": first_pose}, 422, f"{FRAMES} labels but 1 poses"),
        ({"patient_id": "no/such"}, 422, "invalid patient id"),
        ({"patient_id": f"{pid}-unknown"}, 404, "no airway map"),
        ({"map_version": 9}, 404, "version 9"),
    ]
    for overrides, code, expected in checks:
        r = submit(client, pid, phantom_case, **overrides)
        assert r.status_code == code, (overrides.keys(), r.text)
        assert expected in json.dumps(r.json()), (expected, r.json())
        assert str(data_dir) not in r.text
    r = client.post("/v1/jobs", headers=AUTH, data={"patient_id": pid})
    assert r.status_code == 422  # FastAPI's own: video and camera missing
    assert {e["loc"][-1] for e in r.json()["detail"]} == {"video", "camera"}
    assert job_folders(data_dir) == before

    assert client.get("/v1/jobs/not-a-job", headers=AUTH).status_code == 422
    assert client.get(f"/v1/jobs/{'A' * 32}", headers=AUTH).status_code == 422
    r = client.get(f"/v1/jobs/{uuid.uuid4().hex}", headers=AUTH)
    assert r.status_code == 404 and "unknown job" in r.json()["detail"]
    r = client.get(f"/v1/jobs/{uuid.uuid4().hex}/results/poses.tum", headers=AUTH)
    assert r.status_code == 404


def test_an_oversize_video_is_413(redis_url: str, data_dir: Path, pid: str) -> None:
    with TestClient(create_app(make_settings(redis_url, data_dir, max_upload_mb=1))) as c:
        before = job_folders(data_dir)
        r = c.post("/v1/jobs", headers=AUTH, data={"patient_id": pid}, files={
            "video": ("video.mp4", b"\0" * (2 * MB)), "camera": ("camera.json", b"{}")})
        assert r.status_code == 413 and "limited to 1 MB" in r.json()["detail"]
        assert job_folders(data_dir) == before


def test_a_camera_matrix_that_is_not_3x3_finite_is_422_not_500(
        client: TestClient, pid: str, y_files: tuple[Path, Path], data_dir: Path) -> None:
    # found by tests/integration/test_rest_fuzz.py: K = [[1]] was an IndexError (500)
    assert upload(client, pid, *y_files).status_code == 201
    before = job_folders(data_dir)
    good_row = [100.0, 0.0, 16.0]
    for K in ([[1.0]], [good_row, [0.0, 100.0]], [good_row, [0.0, 100.0, 12.0]],  # noqa: N806
              [good_row, [0.0, 100.0, 12.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]):
        camera = json.dumps({"K": K, "width": 32, "height": 24, "fps": 10}).encode()
        r = client.post("/v1/jobs", headers=AUTH, data={"patient_id": pid}, files={
            "video": ("video.mp4", b"not read: the camera is checked first"),
            "camera": ("camera.json", camera)})
        assert r.status_code == 422, (K, r.text)
        assert "camera.json: invalid camera description" in r.json()["detail"]
        assert "K" in r.json()["detail"]
    camera = b'{"K": [[1e999, 0, 16], [0, 100, 12], [0, 0, 1]], "width": 32, "height": 24, "fps": 10}'
    r = client.post("/v1/jobs", headers=AUTH, data={"patient_id": pid}, files={
        "video": ("video.mp4", b"x"), "camera": ("camera.json", camera)})
    assert r.status_code == 422 and "finite" in r.json()["detail"], r.text
    assert job_folders(data_dir) == before


def test_a_job_with_scope_optics_takes_the_mask_upload_and_checks_the_crop(
        client: TestClient, pid: str, y_files: tuple[Path, Path], data_dir: Path,
        tmp_path: Path) -> None:
    """camera.json's optics go to the job's case folder: a mask field of view needs
    its image (``fov_mask``, stored as fov.png; the path camera.json named is never
    read), the video's frames must contain the crop."""
    import cv2

    from breathvl.io.case import read_scope
    from breathvl.io.video import write_video

    assert upload(client, pid, *y_files).status_code == 201
    camera = {"K": [[30.0, 0, 16.0], [0, 30.0, 12.0], [0, 0, 1]], "width": 32, "height": 24,
              "fps": 10, "optics": {"crop": [6, 4, 32, 24],
                                    "fov": {"kind": "mask", "file": "/etc/hostname"}}}
    mask = np.zeros((24, 32), np.uint8)
    mask[2:22, 3:29] = 255
    ok_png = cv2.imencode(".png", mask)[1].tobytes()
    small_png = cv2.imencode(".png", mask[:10, :10])[1].tobytes()
    videos = {}
    for name, (w, h) in {"recorded": (44, 30), "cropped": (32, 24)}.items():
        videos[name] = tmp_path / f"{name}.mp4"
        write_video(videos[name], [np.full((h, w, 3), 80 + 20 * i, np.uint8) for i in range(3)],
                    10.0, w, h)

    def job(video: str, fov_mask: bytes | None, cam: dict[str, Any] = camera) -> Any:
        files: dict[str, Any] = {"video": ("video.mp4", videos[video].read_bytes()),
                                 "camera": ("camera.json", json.dumps(cam).encode())}
        if fov_mask is not None:
            files["fov_mask"] = ("fov.png", fov_mask)
        return client.post("/v1/jobs", headers=AUTH, data={"patient_id": pid}, files=files)

    before = job_folders(data_dir)
    no_mask = {**camera, "optics": {"crop": [6, 4, 32, 24]}}
    for r, words in ((job("recorded", None), "upload its image as fov_mask"),
                     (job("recorded", small_png), "is 10x10 px, the frame 32x24"),
                     (job("recorded", ok_png, no_mask), "have no mask field of view"),
                     (job("cropped", ok_png), "do not contain camera.json's optics crop")):
        assert r.status_code == 422, r.text
        assert words in r.json()["detail"]
        assert "/etc/hostname" not in r.text
    assert job_folders(data_dir) == before
    r = job("recorded", ok_png)
    assert r.status_code == 202, r.text
    case = JobPaths.of(data_dir, r.json()["job_id"]).case
    k, _, optics = read_scope(case / "camera.json")
    assert optics is not None and optics.crop == (6, 4, 32, 24)
    assert optics.fov is not None and optics.fov.mask_file == case / "fov.png"
    np.testing.assert_array_equal(optics.fov_mask(k.width, k.height), mask > 0)
