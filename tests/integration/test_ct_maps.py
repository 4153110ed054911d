"""A map from a patient's CT through the real stack: ``POST /v1/patients/{id}/ct``
(TestClient, in process) against a real redis-server and a real worker
(``python -m services.worker``, a subprocess), and ``breathvl map build --ct`` in
process for the reference.

The CT is synthetic (breathvl.ct.synthetic): a chest around phantom seed 0's airway
at 1.5 mm, built once for the module, uploaded as a NIfTI file and as a zip of a
DICOM series that carries identifying header values, which must appear nowhere in
what the stack stores or logs.
"""

from __future__ import annotations

import gzip
import io
import json
import logging
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np
import pydicom
import pytest
import redis
from fastapi.testclient import TestClient

from breathvl.airway.assemble import write_built_map
from breathvl.airway.io import load_map, map_from_blob
from breathvl.ct.build import build_map_from_ct
from breathvl.ct.dicom_write import write_dicom_series
from breathvl.ct.synthetic import ct_from_airway_mesh
from breathvl.ct.volume import CTVolume
from breathvl.sim.phantom import PhantomSettings, generate_phantom_tree
from breathvl.sim.surface import surface_from_tree
from services.common.jobs import JobPaths
from services.gateway.rest import create_app
from services.gateway.settings import GatewaySettings
from tests.stack.processes import ServiceProcess, free_port
from tests.stack.rest import poll_job

TOKEN = "m" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SPACING_MM = 1.5
SECRETS = {"patient_name": "Doe^Jane^Quincy", "patient_id": "PID-77341-SECRET",
           "patient_birth_date": "19450317", "institution_name": "St Example Infirmary",
           "study_description": "CHEST HIRES SECRETSTUDY", "accession_number": "ACC99887766"}
"""Identifying DICOM header values of the uploaded series."""
EXTRA_SECRETS = {"ReferringPhysicianName": "Dr^Watson^Xavier", "OperatorsName": "Op^Zelda",
                 "StudyDate": "20261201", "SeriesDescription": "SECRET SERIES LABEL"}


# ---- fixtures ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def worker(redis_url: str, data_dir: Path,
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = ServiceProcess("worker", env={"BREATHVL_REDIS_URL": redis_url,
                                         "BREATHVL_DATA_DIR": str(data_dir),
                                         "BREATHVL_LOG_LEVEL": "DEBUG"},
                          logdir=tmp_path_factory.mktemp("logs")).start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture
def client(redis_url: str, data_dir: Path) -> Iterator[TestClient]:
    closed = [f"127.0.0.1:{free_port()}" for _ in range(3)]
    app = create_app(GatewaySettings(
        redis_url=redis_url, api_token=TOKEN, api_token_file=None, data_dir=data_dir,
        perception_target=closed[0], registration_target=closed[1], vlm_target=closed[2]))
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def chest_ct() -> CTVolume:
    tree = generate_phantom_tree(0, PhantomSettings())
    return ct_from_airway_mesh(surface_from_tree(tree, voxel_size=1.0, target_faces=20_000),
                               SPACING_MM, seed=0)


@pytest.fixture(scope="module")
def ct_files(chest_ct: CTVolume, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The CT as a NIfTI file, a DICOM folder with identifying values, and its zip."""
    d = tmp_path_factory.mktemp("ct")
    nifti = d / "chest.nii.gz"
    ras = chest_ct.in_frame("RAS")
    nib.save(nib.Nifti1Image(np.rint(ras.hu).astype(np.int16), ras.affine), str(nifti))
    folder = d / "Doe_Jane_dicom"
    write_dicom_series(chest_ct, folder, slope=1.0, intercept=-1024.0,
                       instance_numbers="random", flip_rows=True, seed=3, **SECRETS,
                       extra=EXTRA_SECRETS)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, f"Doe_Jane_dicom/{p.name}")
    zipped = d / "doe_jane.zip"
    zipped.write_bytes(buf.getvalue())
    return {"nifti": nifti, "dicom": folder, "zip": zipped}


@pytest.fixture
def pid() -> str:
    return f"CT-{uuid.uuid4().hex[:10]}"


def upload(client: TestClient, pid: str, path: Path, name: str | None = None) -> str:
    with path.open("rb") as f:
        r = client.post(f"/v1/patients/{pid}/ct", headers=AUTH,
                        files={"ct": (name or path.name, f, "application/octet-stream")})
    assert r.status_code == 202, r.text
    return str(r.json()["job_id"])


def wait(client: TestClient, pid: str, job_id: str, timeout: float = 300.0
         ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    return poll_job(client, f"/v1/patients/{pid}/ct/{job_id}", AUTH, timeout, 0.1)


def all_redis_text(url: str) -> str:
    """Every key and value in the Redis database, as text (binary values decoded
    leniently), for searching."""
    c = redis.Redis.from_url(url)
    parts: list[bytes] = []
    for key in c.scan_iter(count=1000):
        parts.append(key)
        kind = c.type(key).decode()
        if kind == "string":
            parts.append(c.get(key) or b"")
        elif kind == "hash":
            for k, v in c.hgetall(key).items():
                parts += [k, v]
        elif kind == "list":
            parts += c.lrange(key, 0, -1)
        elif kind == "set":
            parts += list(c.smembers(key))
        elif kind == "zset":
            parts += [m for m, _ in c.zrange(key, 0, -1, withscores=True)]
        elif kind == "stream":
            for _, fields in c.xrange(key):
                for k, v in fields.items():
                    parts += [k, v]
    return "\n".join(p.decode("latin-1") for p in parts)


def file_text(path: Path) -> str:
    data = path.read_bytes()
    if data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    return data.decode("latin-1")


def needles(folder: Path) -> list[str]:
    """The identifying strings of the series: the header values (and their parts
    without DICOM's ``^``) and the UIDs the writer generated."""
    out = set()
    for v in (*SECRETS.values(), *EXTRA_SECRETS.values()):
        out.add(v)
        out.update(p for p in v.split("^") if len(p) >= 4)
    ds = pydicom.dcmread(next(iter(sorted(folder.iterdir()))), stop_before_pixels=True)
    out.update({str(ds.StudyInstanceUID), str(ds.SeriesInstanceUID)})
    for p in sorted(folder.iterdir()):
        out.add(str(pydicom.dcmread(p, stop_before_pixels=True).SOPInstanceUID))
    return sorted(out)


# ---- tests -----------------------------------------------------------------------------
def test_a_nifti_ct_becomes_the_map_that_map_build_ct_writes(
        client: TestClient, worker: ServiceProcess, pid: str, data_dir: Path,
        ct_files: dict[str, Path], tmp_path: Path) -> None:
    job_id = upload(client, pid, ct_files["nifti"])
    last, seen = wait(client, pid, job_id)
    assert last["status"] == "finished", last
    assert last["stage"] == "done" and last["progress"] == 1.0 and last["error"] is None
    stages = [s["stage"] for s in seen]
    assert "queued" in stages or "reading" in stages
    assert {"segmenting", "centerlines and surface"} & set(stages), stages
    progress = [s["progress"] for s in seen]
    assert progress == sorted(progress)
    stored = last["map"]
    assert stored["patient_id"] == pid and stored["version"] == 1 and stored["source"] == "ct"
    assert set(last["results"]) == {"build.json", "map.html", "airway_mask.nii.gz"}
    # the CT leaves the server with the job
    assert not JobPaths.of(data_dir, job_id).case.exists()

    # what map build --ct writes is what was stored
    built = build_map_from_ct(ct_files["nifti"])
    write_built_map(tmp_path / "map", built)
    ref = load_map(tmp_path / "map" / "airway.ply", tmp_path / "map" / "centerline.json")
    blob = client.get(f"/v1/patients/{pid}/map", headers=AUTH)
    assert blob.status_code == 200
    got = map_from_blob(blob.content)
    assert np.array_equal(got.mesh.vertices, ref.mesh.vertices)
    assert np.array_equal(got.mesh.faces, ref.mesh.faces)
    assert [b.name for b in got.tree] == [b.name for b in ref.tree]
    for a, b in zip(got.tree, ref.tree, strict=True):
        assert np.array_equal(a.points, b.points) and np.array_equal(a.radii, b.radii)
    report = json.loads(client.get(f"/v1/patients/{pid}/ct/{job_id}/results/build.json",
                                   headers=AUTH).content)
    assert report["names"] == build_summary_names(tmp_path / "map")
    page = client.get(f"/v1/patients/{pid}/ct/{job_id}/results/map.html", headers=AUTH)
    assert page.status_code == 200 and "coronal projection" in page.text
    assert page.headers["content-security-policy"].startswith("default-src 'none'")
    mask = client.get(f"/v1/patients/{pid}/ct/{job_id}/results/airway_mask.nii.gz",
                      headers=AUTH)
    img = nib.Nifti1Image.from_bytes(gzip.decompress(mask.content))
    assert img.shape == ct_files_shape(ct_files["nifti"])
    assert 0 < int(np.asanyarray(img.dataobj).sum())


def build_summary_names(folder: Path) -> Any:
    return json.loads((folder / "build.json").read_text())["names"]


def ct_files_shape(path: Path) -> tuple[int, ...]:
    return tuple(nib.load(str(path)).shape)


def test_a_dicom_zip_leaves_no_header_value_anywhere(
        client: TestClient, worker: ServiceProcess, pid: str, data_dir: Path,
        redis_url: str, ct_files: dict[str, Path], caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    job_id = upload(client, pid, ct_files["zip"])
    last, _ = wait(client, pid, job_id)
    assert last["status"] == "finished", last
    assert last["map"]["branches"] > 10
    texts = {"redis": all_redis_text(redis_url),
             "gateway log": "\n".join(r.getMessage() + json.dumps(r.__dict__, default=str)
                                      for r in caplog.records),
             "worker log": worker.log.read_text(errors="replace"),
             "status": json.dumps(last),
             "map blob": client.get(f"/v1/patients/{pid}/map",
                                    headers=AUTH).content.decode("latin-1")}
    for p in data_dir.rglob("*"):
        if p.is_file():
            texts[f"file {p.relative_to(data_dir)}"] = file_text(p)
    for name in last["results"]:
        r = client.get(f"/v1/patients/{pid}/ct/{job_id}/results/{name}", headers=AUTH)
        texts[f"result {name}"] = (gzip.decompress(r.content) if name.endswith(".gz")
                                   else r.content).decode("latin-1")
    found = [(n, where) for n in needles(ct_files["dicom"]) for where, t in texts.items()
             if n.lower() in t.lower()]
    assert found == []
    # and the zip's folder and file names are not kept either
    assert not any("doe" in t.lower() and "jane" in t.lower() for t in texts.values())


def test_a_ct_that_is_not_a_chest_ct_fails_with_its_reason_and_stores_nothing(
        client: TestClient, worker: ServiceProcess, pid: str, data_dir: Path,
        tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    water = (40.0 + 20.0 * rng.standard_normal((60, 60, 60))).astype(np.int16)
    path = tmp_path / "phantom.nii.gz"
    nib.save(nib.Nifti1Image(water, np.diag([2.0, 2.0, 2.0, 1.0])), str(path))
    job_id = upload(client, pid, path)
    last, _ = wait(client, pid, job_id)
    assert last["status"] == "failed" and last["stage"] == "failed"
    assert "not a chest CT" in last["error"], last["error"]
    assert str(data_dir) not in last["error"]
    assert last["map"] is None and last["results"] == []
    assert client.get(f"/v1/patients/{pid}", headers=AUTH).status_code == 404
    assert not JobPaths.of(data_dir, job_id).case.exists()
    assert not JobPaths.of(data_dir, job_id).results.exists()


def test_a_segmentation_that_fails_the_map_checks_stores_nothing(
        client: TestClient, worker: ServiceProcess, pid: str, chest_ct: CTVolume,
        tmp_path: Path) -> None:
    """The chest CT with every bronchus below the trachea filled with tissue: a
    trachea and lungs, but no tree to name."""
    ras = chest_ct.in_frame("RAS")
    hu = ras.hu.copy()
    z = ras.to_world(np.argwhere(np.ones(hu.shape, dtype=bool)))[:, 2].reshape(hu.shape)
    air = hu < -950
    top = z[air].max()
    hu[air & (z < top - 60.0)] = 40.0
    path = tmp_path / "no-bronchi.nii.gz"
    nib.save(nib.Nifti1Image(np.rint(hu).astype(np.int16), ras.affine), str(path))
    job_id = upload(client, pid, path)
    last, _ = wait(client, pid, job_id)
    assert last["status"] == "failed", last
    assert last["error"] and "Traceback" not in last["error"]
    assert client.get(f"/v1/patients/{pid}", headers=AUTH).status_code == 404


def test_the_dicom_series_of_a_ct_gives_the_map_of_its_nifti(ct_files: dict[str, Path]) -> None:
    """Names that say nothing, InstanceNumber in random order, a rescale and mirrored
    row cosines: the same voxels, so the same map (the build's canonical layout)."""
    from breathvl.airway.map_difference import map_difference

    a = build_map_from_ct(ct_files["nifti"])
    b = build_map_from_ct(ct_files["dicom"])
    assert (a.amap.tree.orientation, b.amap.tree.orientation) == ("RAS", "LPS")
    d = map_difference(a.amap, b.amap, surface_samples=1000)
    assert d["names_only_in_a"] == d["names_only_in_b"] == []
    assert d["major_max_mm"] is not None and d["major_max_mm"] <= 2.0
    assert d["surface"]["p95_mm"] <= 0.5
