"""The security review's checks (docs/security.md) against the real stack: redis-server,
perception, registration, vlm, the gateway and a worker as processes on loopback.

- the API token (right or wrong) never reaches a log line, ``/metrics`` or an error
  body, through REST calls, ``Track`` sessions and a job;
- no patient id reaches a log line (only its tag, ``patient_tag``);
- uploads cannot write outside ``BREATHVL_DATA_DIR``: hostile multipart file names
  (``../``, absolute, NUL, very long, names of existing files) on map and job uploads
  and hostile member names inside a map blob;
- a bad TLS setting stops each service at start with one line naming the variable.

One 6-frame phantom case (seed 11) and one stack for the module (about a minute on
2 cores, most of it the case and the services' start).
"""

from __future__ import annotations

import hashlib
import io
import os
import subprocess
import sys
import time
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest

from breathvl.airway.io import BLOB_MAGIC, load_map, map_to_blob
from breathvl.io.case import read_camera
from breathvl.io.video import read_frames
from breathvl_wire.v1 import tracking_pb2, tracking_pb2_grpc
from services.common import wire
from services.common.patients import patient_tag
from tests.stack.processes import REPO, free_port
from tests.stack.services import TOKEN, Stack, start_stack

pytestmark = pytest.mark.slow

PATIENT = "Zq9SecurityPatient7K"  # distinctive: searched for in every log line
UNKNOWN_PATIENT = "Xw4NeverStoredPatient"
WRONG_TOKEN = "wrong-token-Vb81Qp0rStUvWxYz"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WRONG = {"Authorization": f"Bearer {WRONG_TOKEN}"}
SECRETS = (TOKEN, WRONG_TOKEN)
PATIENT_IDS = (PATIENT, UNKNOWN_PATIENT)


# ---- fixtures ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def case_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from breathvl.sim.case import CaseSettings, generate_case

    out = tmp_path_factory.mktemp("security_case")
    generate_case(out, CaseSettings(seed=11, frames=6, degradations="none"))
    return out


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The stack with the services' temporary folder (TMPDIR) in ``workdir/tmp``
    (watched by the upload tests) and ``/metrics`` on every service."""
    workdir = tmp_path_factory.mktemp("security_stack")
    (workdir / "tmp").mkdir()
    (workdir / "tmp-worker").mkdir()  # the worker's (matplotlib's cache) is not watched
    s = start_stack(workdir, names=())
    try:
        for name in ("perception", "registration", "vlm", "gateway", "worker"):
            proc = s.service(name)
            proc.env["TMPDIR"] = str(workdir / ("tmp-worker" if name == "worker" else "tmp"))
            if name in ("perception", "registration", "vlm"):
                s.ports[f"metrics-{name}"] = free_port()
                proc.env["BREATHVL_METRICS_PORT"] = str(s.ports[f"metrics-{name}"])
            proc.start()
        yield s
    finally:
        s.stop()


def rest(stack: Stack) -> httpx.Client:
    return httpx.Client(base_url=stack.rest, timeout=120)


@pytest.fixture(scope="module")
def exercised(stack: Stack, case_dir: Path) -> dict[str, Any]:
    """Every kind of traffic, with the right and a wrong token: REST map calls, a job
    run to the end by the worker, Track sessions. Returns the error bodies seen."""
    bodies: list[str] = []
    with rest(stack) as c:
        with (case_dir / "airway.ply").open("rb") as m, \
                (case_dir / "centerline.json").open("rb") as cl:
            r = c.post(f"/v1/patients/{PATIENT}/map", headers=AUTH,
                       files={"mesh": ("airway.ply", m), "centerline": ("centerline.json", cl)})
        assert r.status_code == 201, r.text
        for method, url in (("GET", "/v1/patients"), ("GET", f"/v1/patients/{PATIENT}"),
                            ("GET", f"/v1/patients/{PATIENT}/map")):
            assert c.request(method, url, headers=AUTH).status_code == 200
            for headers in (WRONG, {"Authorization": WRONG_TOKEN}, {}):
                r = c.request(method, url, headers=headers)
                assert r.status_code == 401
                bodies.append(r.text)
        r = c.get(f"/v1/patients/{UNKNOWN_PATIENT}", headers=AUTH)
        assert r.status_code == 404
        bodies.append(r.text)
        r = c.post(f"/v1/patients/{PATIENT}/map", headers=AUTH,
                   files={"blob": ("x.bvlmap", b"not a blob")})
        assert r.status_code == 422
        bodies.append(r.text)
        files = {n: (n, (case_dir / n).read_bytes()) for n in
                 ("video.mp4", "camera.json", "poses_gt.tum", "labels.jsonl")}
        fields = {"video": files["video.mp4"], "camera": files["camera.json"],
                  "poses_gt": files["poses_gt.tum"], "labels": files["labels.jsonl"]}
        r = c.post("/v1/jobs", headers=WRONG, data={"patient_id": PATIENT}, files=fields)
        assert r.status_code == 401
        bodies.append(r.text)
        r = c.post("/v1/jobs", headers=AUTH, data={"patient_id": UNKNOWN_PATIENT}, files=fields)
        assert r.status_code == 404
        bodies.append(r.text)
        r = c.post("/v1/jobs", headers=AUTH, data={"patient_id": PATIENT}, files=fields)
        assert r.status_code == 202, r.text
        job_id = r.json()["job_id"]
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            job = c.get(f"/v1/jobs/{job_id}", headers=AUTH).json()
            if job["status"] in ("finished", "failed"):
                break
            time.sleep(0.5)
        assert job["status"] == "finished", job
        metrics = [c.get("/metrics").text]
    for name in ("perception", "registration", "vlm"):
        metrics.append(httpx.get(f"http://127.0.0.1:{stack.ports[f'metrics-{name}']}/metrics",
                                 timeout=10).text)
    details = track_sessions(stack, case_dir)
    return {"bodies": bodies, "details": details, "metrics": metrics, "job_id": job_id}


def track_sessions(stack: Stack, case_dir: Path) -> list[str]:
    """A tracked session (3 frames) with the token; refused ones with a wrong token,
    no token and an unknown patient. Returns the refusals' details."""
    k, fps = read_camera(case_dir / "camera.json")
    frames = list(read_frames(case_dir / "video.mp4"))[:3]

    def requests(patient: str) -> list[tracking_pb2.TrackRequest]:
        out = [tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
            patient_id=patient, camera=wire.intrinsics_to_proto(k), fps=fps,
            method="breath-vl", options=tracking_pb2.SessionOptions(backpressure="wait")))]
        out += [tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
            image=wire.encode_image(f, "jpeg"), index=i, timestamp=i / fps))
            for i, f in enumerate(frames)]
        return out

    details = []
    with grpc.insecure_channel(stack.gateway) as ch:
        stub = tracking_pb2_grpc.TrackerStub(ch)
        answers = list(stub.Track(iter(requests(PATIENT)), timeout=300,
                                  metadata=(("authorization", f"Bearer {TOKEN}"),)))
        assert sum(a.WhichOneof("response") == "pose" for a in answers) == 3
        for patient, metadata, code in (
                (PATIENT, (("authorization", f"Bearer {WRONG_TOKEN}"),),
                 grpc.StatusCode.UNAUTHENTICATED),
                (PATIENT, (("authorization", WRONG_TOKEN),), grpc.StatusCode.UNAUTHENTICATED),
                (PATIENT, (), grpc.StatusCode.UNAUTHENTICATED),
                (UNKNOWN_PATIENT, (("authorization", f"Bearer {TOKEN}"),),
                 grpc.StatusCode.NOT_FOUND)):
            with pytest.raises(grpc.RpcError) as err:
                list(stub.Track(iter(requests(patient)), timeout=60, metadata=metadata))
            assert err.value.code() == code, err.value
            details.append(str(err.value.details()))
    return details


def log_lines(stack: Stack) -> list[str]:
    files = sorted((stack.workdir / "logs").glob("*.log")) + [stack.workdir / "redis" /
                                                               "redis.log"]
    assert {f.stem for f in files} >= {"perception", "registration", "vlm", "gateway",
                                       "worker", "redis"}
    return [ln for f in files for ln in f.read_text(errors="replace").splitlines()]


# ---- the token, patient ids ----------------------------------------------------------
def test_no_token_right_or_wrong_in_any_log_line(stack: Stack,
                                                 exercised: dict[str, Any]) -> None:
    lines = log_lines(stack)
    assert len(lines) > 10
    leaks = [ln for ln in lines if any(s in ln for s in SECRETS)]
    assert not leaks, leaks[:5]


def test_no_token_in_metrics_or_error_bodies(exercised: dict[str, Any]) -> None:
    texts = exercised["metrics"] + exercised["bodies"] + exercised["details"]
    assert all("breathvl_" in m for m in exercised["metrics"])
    leaks = [t for t in texts if any(s in t for s in SECRETS)]
    assert not leaks, leaks[:3]


def test_no_patient_id_in_any_log_line_only_its_tag(stack: Stack,
                                                    exercised: dict[str, Any]) -> None:
    lines = log_lines(stack)
    leaks = [ln for ln in lines if any(p.lower() in ln.lower() for p in PATIENT_IDS)]
    assert not leaks, leaks[:5]
    # the tag stands in for it: the gateway's, registration's and vlm's lines carry it
    tagged = {ln.split('"service": "')[1].split('"')[0] for ln in lines
              if patient_tag(PATIENT) in ln and '"service": "' in ln}
    assert {"gateway", "registration"} <= tagged, tagged


def test_no_patient_id_in_metrics(exercised: dict[str, Any]) -> None:
    for text in exercised["metrics"]:
        assert not any(p in text for p in PATIENT_IDS)


# ---- uploads stay in the data folder -------------------------------------------------
def snapshot(*roots: Path, skip: tuple[Path, ...] = ()) -> dict[str, tuple[int, str]]:
    """Every file under ``roots`` (but ``skip``): path -> (size, sha256)."""
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = [d for d in dirnames if Path(dirpath, d) not in skip]
            for f in filenames:
                p = Path(dirpath, f)
                if p.is_file() and not p.is_symlink():
                    out[str(p)] = (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def hostile_names(stack: Stack, marker: str, suffix: str) -> list[str]:
    outside = stack.workdir / "outside"
    return [
        f"../../../../{marker}{suffix}",
        f"../{marker}{suffix}",
        f"..\\..\\{marker}{suffix}",
        f"{outside}/{marker}{suffix}",
        f"/tmp/{marker}{suffix}",
        f"{marker}\x00{suffix}",
        f"{marker}{suffix}\x00.sh",
        "a" * 4096 + suffix,
        f"{stack.workdir / 'redis' / 'redis.log'}",  # an existing file
        f"../../../../{'../' * 20}etc/passwd",
        "camera.json", "video.mp4", "centerline.json",  # the names the gateway writes
    ]


def multipart(fields: dict[str, tuple[str, bytes]], data: dict[str, str]) -> tuple[bytes, str]:
    """A multipart body written by hand: the file names go out byte for byte (NUL,
    backslashes), which httpx would escape."""
    boundary = uuid.uuid4().hex
    parts = []
    for k, v in data.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n'
                     f"{v}\r\n".encode())
    for k, (filename, content) in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"; '
                     f'filename="{filename}"\r\nContent-Type: application/octet-stream'
                     "\r\n\r\n".encode("utf-8", "surrogateescape") + content + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def post_raw(c: httpx.Client, url: str, fields: dict[str, tuple[str, bytes]],
             data: dict[str, str] | None = None) -> httpx.Response:
    body, ctype = multipart(fields, data or {})
    return c.post(url, content=body, headers={**AUTH, "Content-Type": ctype})


def assert_nothing_escaped(stack: Stack, before: dict[str, tuple[int, str]], marker: str,
                           what: str) -> None:
    after = watched(stack)
    changed = {p for p in set(before) | set(after) if before.get(p) != after.get(p)}
    assert not changed, f"{what}: files changed outside the data folder: {sorted(changed)}"
    for root in (REPO, REPO.parent, Path("/tmp"), stack.workdir, stack.workdir / "tmp",
                 Path.cwd()):
        found = list(root.glob(f"{marker}*"))
        assert not found, f"{what}: {found}"


def watched(stack: Stack) -> dict[str, tuple[int, str]]:
    """The stack's folder but the data folder, the logs and Redis' own files; the
    services' TMPDIR included (left empty after each request)."""
    w = stack.workdir
    return snapshot(w, skip=(w / "data", w / "logs", w / "redis", w / "tmp-worker"))


@pytest.fixture(scope="module")
def y_map_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, bytes]:
    """The small Y airway of tests/conftest.py (quick to validate): PLY, centerline."""
    from breathvl.airway.io import write_centerline, write_mesh
    from tests.conftest import y_mesh, y_tree

    d = tmp_path_factory.mktemp("y_map")
    write_mesh(d / "airway.ply", y_mesh())
    write_centerline(d / "centerline.json", y_tree())
    return (d / "airway.ply").read_bytes(), (d / "centerline.json").read_bytes()


def test_hostile_map_upload_file_names_write_nothing_outside_the_data_folder(
        stack: Stack, y_map_files: tuple[bytes, bytes], exercised: dict[str, Any]) -> None:
    mesh, centerline = y_map_files
    with rest(stack) as c:
        for i, name in enumerate(hostile_names(stack, marker := f"esc{uuid.uuid4().hex[:8]}",
                                               ".ply")):
            before = watched(stack)
            for fields in ({"mesh": (name, mesh), "centerline": ("centerline.json", centerline)},
                           {"mesh": ("airway.ply", mesh), "centerline": (name, centerline)},
                           {"blob": (name, BLOB_MAGIC + b"x")}):
                r = post_raw(c, f"/v1/patients/sec-{i}/map", fields)
                assert r.status_code in (201, 400, 422), (name[:80], r.status_code, r.text)
                assert r.status_code < 500
            assert_nothing_escaped(stack, before, marker, f"map upload named {name[:80]!r}")


def test_hostile_job_upload_file_names_write_nothing_outside_the_data_folder(
        stack: Stack, case_dir: Path, exercised: dict[str, Any]) -> None:
    content = {n: (case_dir / n).read_bytes() for n in
               ("video.mp4", "camera.json", "poses_gt.tum", "labels.jsonl")}
    plain = {"video": "video.mp4", "camera": "camera.json", "poses_gt": "poses_gt.tum",
             "labels": "labels.jsonl"}
    marker = f"esc{uuid.uuid4().hex[:8]}"
    names = hostile_names(stack, marker, ".mp4")
    with rest(stack) as c:
        # every hostile name in every file field; an unknown patient stops each job
        # after the uploads are parsed (404), and one real job takes them all
        for field in plain:
            before = watched(stack)
            for name in names:
                fields = {f: (name if f == field else fn, content[fn])
                          for f, fn in plain.items()}
                r = post_raw(c, "/v1/jobs", fields, {"patient_id": UNKNOWN_PATIENT})
                assert r.status_code in (400, 404, 422), (field, name[:80], r.text)
            assert_nothing_escaped(stack, before, marker, f"job field {field}")
        before = watched(stack)
        fields = {f: (names[i], content[fn]) for i, (f, fn) in enumerate(plain.items())}
        r = post_raw(c, "/v1/jobs", fields, {"patient_id": PATIENT})
        assert r.status_code == 202, r.text
        job_dir = stack.workdir / "data" / "jobs" / r.json()["job_id"] / "case"
        assert sorted(p.name for p in job_dir.iterdir()) == sorted(
            ["airway.ply", "camera.json", "centerline.json", "labels.jsonl", "poses_gt.tum",
             "video.mp4"])
        assert (job_dir / "video.mp4").read_bytes() == content["video.mp4"]
        assert_nothing_escaped(stack, before, marker, "job with hostile names")


def hostile_blob(good: bytes, marker: str, outside: Path) -> list[bytes]:
    """Map blobs whose zip members try to escape: '../' and absolute member names,
    beside or instead of the real ones."""
    with zipfile.ZipFile(io.BytesIO(good[len(BLOB_MAGIC):])) as z:
        members = {n: z.read(n) for n in z.namelist()}
    out = []
    for prefix in ("../../", f"{outside}/", "/tmp/", "..\\..\\", "a/../../../"):
        for replace in (False, True):
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as z:
                for n, data in members.items():
                    z.writestr(prefix + marker + n if replace else n, data)
                z.writestr(f"{prefix}{marker}.npy", members["meta.npy"])
            out.append(BLOB_MAGIC + buf.getvalue())
    return out


def test_hostile_names_inside_a_map_blob_write_nothing_outside_the_data_folder(
        stack: Stack, y_map_files: tuple[bytes, bytes], exercised: dict[str, Any],
        tmp_path: Path) -> None:
    (tmp_path / "airway.ply").write_bytes(y_map_files[0])
    (tmp_path / "centerline.json").write_bytes(y_map_files[1])
    good = map_to_blob(load_map(tmp_path / "airway.ply", tmp_path / "centerline.json"))
    marker = f"esc{uuid.uuid4().hex[:8]}"
    with rest(stack) as c:
        for i, blob in enumerate(hostile_blob(good, marker, stack.workdir / "outside")):
            before = watched(stack)
            r = c.post(f"/v1/patients/blob-{i}/map", headers=AUTH,
                       files={"blob": ("map.bvlmap", blob)})
            # beside the real members or instead of them: a blob holds exactly the
            # members map_to_blob writes, anything else is refused, naming them
            assert r.status_code == 422, (i, r.text)
            assert "members" in r.text and "expected" in r.text, (i, r.text)
            assert_nothing_escaped(stack, before, marker, f"blob {i}")


def test_the_temporary_folder_is_left_empty(stack: Stack,
                                            exercised: dict[str, Any]) -> None:
    """Map uploads are read in a temporary folder of the gateway's TMPDIR and the
    multipart parser spools there: nothing is left behind."""
    assert list((stack.workdir / "tmp").iterdir()) == []


# ---- TLS start-up errors -------------------------------------------------------------
@pytest.fixture(scope="module")
def pems(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pems")
    for n in ("a", "b"):
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days",
                        "1", "-subj", "/CN=localhost", "-keyout", str(d / f"{n}.key"),
                        "-out", str(d / f"{n}.crt")], check=True, capture_output=True)
    (d / "notes.txt").write_text("not PEM\n")
    return d


@pytest.mark.parametrize(("service", "env", "expect"), [
    ("perception", {"BREATHVL_TLS_CERT": "a.crt"},
     "BREATHVL_TLS_CERT is set but BREATHVL_TLS_KEY is not"),
    ("registration", {"BREATHVL_TLS_KEY": "a.key"},
     "BREATHVL_TLS_KEY is set but BREATHVL_TLS_CERT is not"),
    ("vlm", {"BREATHVL_TLS_CERT": "gone.crt", "BREATHVL_TLS_KEY": "a.key"},
     "BREATHVL_TLS_CERT={d}/gone.crt: cannot read the file"),
    ("worker", {"BREATHVL_TLS_CERT": "notes.txt", "BREATHVL_TLS_KEY": "a.key"},
     "BREATHVL_TLS_CERT={d}/notes.txt: not a PEM certificate"),
    ("gateway", {"BREATHVL_TLS_CERT": "a.crt", "BREATHVL_TLS_KEY": "b.key"}, "do not match"),
    ("gateway", {"BREATHVL_INTERNAL_TLS": "1"},
     "BREATHVL_INTERNAL_TLS is on but BREATHVL_TLS_CA is not set"),
])
def test_each_service_refuses_a_bad_tls_setting_with_one_line(
        pems: Path, tmp_path: Path, service: str, env: dict[str, str], expect: str) -> None:
    full = {k: v for k, v in os.environ.items() if not k.startswith("BREATHVL_")}
    full.update({k: v if k == "BREATHVL_INTERNAL_TLS" else str(pems / v)
                 for k, v in env.items()})
    full.update(BREATHVL_API_TOKEN=TOKEN, BREATHVL_REDIS_URL=f"redis://127.0.0.1:{free_port()}/0",
                BREATHVL_DATA_DIR=str(tmp_path), BREATHVL_BIND="127.0.0.1")
    res = subprocess.run([sys.executable, "-m", f"services.{service}"], cwd=REPO, env=full,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    lines = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.strip()]
    assert lines == [f"{service}: " + expect.format(d=pems)] or (
        len(lines) == 1 and lines[0].startswith(f"{service}: ") and
        expect.format(d=pems) in lines[0]), lines
    assert "Traceback" not in res.stderr and TOKEN not in res.stderr


def test_wrong_tokens_are_answered_without_reading_the_body(stack: Stack) -> None:
    """A wrong token is refused before the upload is read: a body far over the
    upload limit still gets a prompt 401, and nothing reaches the disk."""
    before = snapshot(stack.workdir / "data")
    with rest(stack) as c:
        r = c.post("/v1/jobs", headers={**WRONG, "Content-Type": "multipart/form-data; "
                                        "boundary=x"}, content=b"--x\r\n" + b"\0" * 1_000_000)
    assert r.status_code == 401 and WRONG_TOKEN not in r.text
    assert snapshot(stack.workdir / "data") == before
