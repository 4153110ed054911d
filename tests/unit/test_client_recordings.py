"""breathvl-client's recordings commands without a network: `recordings fetch`
unpacks the archive into the folder and refuses an entry outside it; `jobs submit
--recording` sends the folder's files for its patient; `replay` of a live recording
says why its poses differ (against the fake tracker of test_client_track); the
options of `replay`, `recordings` and `track --record` are the ones the docs name."""

from __future__ import annotations

import io
import json
import re
import tarfile
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from google.protobuf import json_format

from breathvl.geometry import Pose
from breathvl.io.case import write_camera
from breathvl.io.recording import RecordingInfo, frame_record, write_recording_info
from breathvl.io.tum import write_tum
from breathvl_client import cli
from breathvl_client.errors import ServerError
from breathvl_client.replay import LIVE_SCHEDULE_NOTE
from breathvl_client.rest import RestClient
from breathvl_wire.v1 import tracking_pb2
from services.common import wire
from tests.unit.test_client_track import TOKEN as ECHO_TOKEN
from tests.unit.test_client_track import EchoTracker, echo_pose
from tests.unit.test_client_track import camera as echo_camera
from tests.unit.test_client_track import frames as echo_frames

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


def recording_folder(folder: Path, schedule: str, method: str, n: int,
                     proposals: int = 0) -> Path:
    """A fetched recording of ``n`` raw frames whose recorded poses are the
    EchoTracker's (test_client_track) moved 51.7 mm along x, with ``proposals``
    lines in proposals.jsonl."""
    folder.mkdir(parents=True)
    write_camera(folder / "camera.json", echo_camera(), 10.0)
    opened = tracking_pb2.OpenSession(patient_id="P7", method=method, fps=10.0)
    write_recording_info(folder, RecordingInfo(
        recording_id=RID, session_id="cd" * 16, patient_id="P7", map_version=3,
        method=method, schedule=schedule, fps=10.0, created=time.time(), state="complete",
        frames=n, open=json_format.MessageToDict(opened)))
    with (folder / "frames.bin").open("wb") as f:
        for k, image in enumerate(echo_frames(n)):
            frame = tracking_pb2.Frame(image=wire.encode_image(image, "raw"), index=k,
                                       timestamp=k / 10.0)
            f.write(frame_record(frame.SerializeToString()))
    moved = [Pose(p.rotation, p.position + [51.7, 0.0, 0.0])
             for p in (echo_pose(k) for k in range(n))]
    write_tum(folder / "poses.tum", [k / 10.0 for k in range(n)], moved)
    (folder / "frames.jsonl").write_text("".join(json.dumps({"t": k / 10.0, "frame": k}) + "\n"
                                                 for k in range(n)))
    (folder / "proposals.jsonl").write_text(
        "".join(json.dumps({"frame": k, "branch": "RMB"}) + "\n" for k in range(proposals)))
    return folder


@pytest.mark.parametrize(("schedule", "method", "recorded_proposals", "proposals_before",
                          "note"), [
    ("live", "navigator", 3, (2,), True),       # the case of the issue: timing explains it
    ("live", "navigator", 0, (2,), True),       # proposals in the replay only
    ("replay", "breath-vl", 3, (2,), False),    # deterministic: a difference is a fault
    ("live", "fam", 0, (), False),              # no semantic loop: no timing to blame
])
def test_replay_of_a_live_recording_says_its_poses_are_not_expected_to_match(
        tracker_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        schedule: str, method: str, recorded_proposals: int,
        proposals_before: tuple[int, ...], note: bool) -> None:
    folder = recording_folder(tmp_path / "rec", schedule, method, 6, recorded_proposals)
    target = tracker_server(EchoTracker(proposals_before=proposals_before))
    rc = cli.main(["--gateway", target, "--token", ECHO_TOKEN, "--no-progress", "replay",
                   "--recording", str(folder)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "largest pose difference to the recording over 6 frames: 51.7 mm, 0 deg" in out
    said = [line for line in out.splitlines() if line.startswith("note: ")]
    assert said == ([f"note: {LIVE_SCHEDULE_NOTE}"] if note else [])
    if note:
        assert "schedule is live" in said[0] and "--schedule replay" in said[0]
    difference = json.loads((folder / "replay" / "track.json").read_text())["pose_difference"]
    assert difference["expected_to_match"] is (not note)
    assert difference["position_mm"] == pytest.approx(51.7, abs=1e-6)
