"""breathvl-client's recordings commands without a network: `recordings fetch`
unpacks the archive into the folder and refuses an entry outside it; `jobs submit
--recording` sends the folder's files for its patient; the options of `replay`,
`recordings` and `track --record` are the ones the docs name."""

from __future__ import annotations

import io
import re
import tarfile
import time
from pathlib import Path

import httpx
import pytest

from breathvl.io.recording import RecordingInfo, write_recording_info
from breathvl_client import cli
from breathvl_client.errors import ServerError
from breathvl_client.rest import RestClient

REPO = Path(__file__).resolve().parents[2]
RID = "ab" * 16


def archive(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in entries.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def client(body: bytes, status: int = 200) -> RestClient:
    def handle(request: httpx.Request) -> httpx.Response:
        assert request.url.path == f"/v1/recordings/{RID}/archive"
        assert request.headers["authorization"] == "Bearer t"
        return httpx.Response(status, content=body)
    return RestClient("http://gw", "t", transport=httpx.MockTransport(handle))


def test_fetch_writes_the_recordings_files_into_the_folder(tmp_path: Path) -> None:
    files = {"recording.json": b"{}", "frames.bin": b"\x00\x01", "poses.tum": b"# t\n"}
    with client(archive({f"{RID}/{k}": v for k, v in files.items()})) as api:
        paths = api.fetch_recording(RID, tmp_path / "rec")
    assert sorted(p.name for p in paths) == sorted(files)
    assert {p.name: p.read_bytes() for p in (tmp_path / "rec").iterdir()} == files


def test_fetch_refuses_an_entry_outside_the_folder(tmp_path: Path) -> None:
    with client(archive({f"{RID}/../evil": b"x"})) as api, \
            pytest.raises(ServerError, match="unexpected entry"):
        api.fetch_recording(RID, tmp_path / "rec")
    assert not (tmp_path / "evil").exists()
    assert list((tmp_path / "rec").iterdir()) == []


def test_jobs_submit_recording_sends_the_folders_video_camera_and_patient(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_recording_info(tmp_path, RecordingInfo(
        recording_id=RID, session_id="cd" * 16, patient_id="P7", map_version=3,
        method="breath-vl", schedule="replay", fps=10.0, created=time.time()))
    (tmp_path / "video.mp4").write_bytes(b"mp4")
    (tmp_path / "camera.json").write_text("{}")
    sent: dict[str, object] = {}

    def submit(self: RestClient, patient: str, video: Path, camera: Path, *rest: object,
               **named: object) -> dict[str, str]:
        sent.update(patient=patient, video=video, camera=camera, rest=rest, named=named)
        return {"job_id": "j" * 32}

    monkeypatch.setattr(RestClient, "submit_job", submit)
    assert cli.main(["--token", "t", "jobs", "submit", "--recording", str(tmp_path)]) == 0
    assert sent == {"patient": "P7", "video": tmp_path / "video.mp4",
                    "camera": tmp_path / "camera.json",
                    "rest": (None, None, "breath-vl", 3),
                    "named": {"fov_mask": None}}  # camera.json has no mask field of view


def options(*path: str) -> set[str]:
    parser = cli.build_parser()
    for name in path:
        action = next(a for a in parser._actions if a.dest in ("command", "action"))
        parser = action.choices[name]  # type: ignore[index]
    connection = {"--gateway", "--rest", "--token", "--tls", "--tls-ca", "--no-progress",
                  "--json", "--help", "-h"}
    return {o for a in parser._actions for o in a.option_strings} - connection


def test_the_help_names_the_options_the_docs_name() -> None:
    readme = (REPO / "clients" / "python" / "README.md").read_text()
    usage = re.search(r"## Usage\n\n```\n(.*?)```", readme, re.S)
    assert usage is not None
    docs = (REPO / "docs" / "recordings.md").read_text()
    for path in (("replay",), ("recordings", "fetch")):
        for opt in options(*path):
            assert opt in usage.group(1), f"{' '.join(path)} {opt} not in the README usage"
    assert "replay --recording DIR [--out DIR] [--max-pending 4]" in docs
    assert "--record" in options("track") and "[--record]" in usage.group(1)
    assert "--recording" in options("jobs", "submit")
    assert "jobs submit --recording DIR" in usage.group(1)
    assert "recordings list | fetch ID --out DIR | delete ID" in usage.group(1)
