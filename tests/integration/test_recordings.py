"""Recorded sessions through the stack: ``options.record``, ``/v1/recordings`` and
``breathvl-client recordings | replay | jobs submit --recording``.

redis-server, the perception, registration and vlm services and the gateway as real
processes on loopback; the phantom case (seed 11, the first 20 frames) streamed with
the client's own ``TrackStream`` (fast, replay schedule: deterministic, PNG frames)
and recorded. The recording is listed, fetched (the archive), checked to hold the
frames as sent, replayed (the poses equal the original session's within 1e-6 mm and
1e-9 in the rotation matrix), submitted as a QA job, and deleted. A second gateway
with a tiny quota stops its recording with a status message while every frame is
still tracked.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from breathvl.io.case import read_camera
from breathvl.io.recording import (
    FRAMES_BIN,
    read_recorded_poses,
    read_recording_info,
)
from breathvl.io.video import read_frames
from breathvl_client.cli import main
from breathvl_client.grpc_track import TrackConfig, TrackOutcome, TrackStream
from breathvl_client.recording import read_recording
from breathvl_client.replay import replay_config
from services.common import wire
from services.gateway.recordings import read_frames_bin
from tests.stack.processes import ServiceProcess, free_port
from tests.stack.services import TOKEN, Stack, running_stack

pytestmark = pytest.mark.slow
FRAMES = 20
PATIENT = "record-11"
AUTH = [("authorization", f"Bearer {TOKEN}")]
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def stack(tracking_case: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with running_stack(tmp_path_factory.mktemp("recordings-stack"), {PATIENT: tracking_case}) as s:
        yield s


@pytest.fixture(scope="module")
def frames(tracking_case: Path) -> list[np.ndarray]:
    return list(read_frames(tracking_case / "video.mp4"))[:FRAMES]


def config(case: Path, record: bool = True) -> TrackConfig:
    k, fps = read_camera(case / "camera.json")
    return TrackConfig(patient_id=PATIENT, camera=k, fps=fps, schedule="replay",
                       image_format="png", fast=True, record=record)


def run(target: str, cfg: TrackConfig, frames: object) -> tuple[TrackOutcome, str | None]:
    with grpc.insecure_channel(target) as ch:
        s = TrackStream(ch, cfg, frames, AUTH)  # type: ignore[arg-type]
        return s.run(), s.recording_id


def cli(stack: Stack, *args: str) -> int:
    return main(["--gateway", stack.gateway, "--rest", stack.rest, "--token", TOKEN,
                 "--no-progress", *args])


@pytest.fixture(scope="module")
def recorded(stack: Stack, tracking_case: Path, frames: list[np.ndarray]
             ) -> tuple[TrackOutcome, str]:
    out, rid = run(stack.gateway, config(tracking_case), frames)
    assert out.error is None, out.error
    assert rid is not None and len(rid) == 32
    return out, rid


@pytest.fixture(scope="module")
def fetched(stack: Stack, recorded: tuple[TrackOutcome, str],
            tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("fetched") / "rec"
    assert cli(stack, "recordings", "fetch", recorded[1], "--out", str(folder)) == 0
    return folder


def test_a_recorded_session_is_listed_with_its_settings(
        stack: Stack, recorded: tuple[TrackOutcome, str],
        capsys: pytest.CaptureFixture[str]) -> None:
    out, rid = recorded
    capsys.readouterr()
    assert cli(stack, "recordings", "list") == 0
    listed = {r["recording_id"]: r for r in json.loads(capsys.readouterr().out)["recordings"]}
    r = listed[rid]
    assert (r["state"], r["frames"], r["patient_id"], r["method"], r["map_version"]) == \
        ("complete", FRAMES, PATIENT, "navigator", 1)
    assert r["bytes"] > 0 and r["session_id"] == out.collector.statuses[0]["session_id"]


def test_the_fetched_recording_is_a_case_with_the_frames_as_sent(
        fetched: Path, recorded: tuple[TrackOutcome, str], frames: list[np.ndarray],
        tracking_case: Path) -> None:
    out, rid = recorded
    for name in ("airway.ply", "centerline.json", "camera.json", "video.mp4", "frames.bin",
                 "poses.tum", "frames.jsonl", "proposals.jsonl", "track.json",
                 "recording.json"):
        assert (fetched / name).is_file(), name
    info = read_recording_info(fetched)
    assert info.recording_id == rid and info.state == "complete"
    assert info.open["options"]["semantic_schedule"] == "replay"
    sent = [wire.encode_image(f, "png").SerializeToString() for f in frames]
    got = list(read_frames_bin(fetched / FRAMES_BIN))
    assert [f.image.SerializeToString() for f in got] == sent  # the client's bytes, not re-encoded
    assert [f.index for f in got] == list(range(FRAMES))
    assert len(list(read_frames(fetched / "video.mp4"))) == FRAMES
    assert read_camera(fetched / "camera.json") == read_camera(tracking_case / "camera.json")
    recorded_poses = read_recorded_poses(fetched)
    _, poses, recs = out.collector.records()
    assert sorted(recorded_poses) == [r["frame"] for r in recs]
    for rec, pose in zip(recs, poses, strict=True):  # poses.tum: 9 significant digits
        assert np.linalg.norm(recorded_poses[rec["frame"]][1].position - pose.position) < 1e-5
    proposals = [json.loads(s) for s in (fetched / "proposals.jsonl").read_text().splitlines()]
    assert len(proposals) == out.collector.proposals > 0


def test_the_replay_gives_the_poses_of_the_original_session(
        stack: Stack, fetched: Path, recorded: tuple[TrackOutcome, str], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    original, _ = recorded
    info = read_recording(fetched)
    replayed, rid = run(stack.gateway, replay_config(fetched, info),
                        read_frames_bin(fetched / FRAMES_BIN))
    assert replayed.error is None and rid is None  # a replay is not recorded again
    _, a, ra = replayed.collector.records()
    _, b, rb = original.collector.records()
    assert [r["frame"] for r in ra] == [r["frame"] for r in rb] == list(range(FRAMES))
    for pa, pb in zip(a, b, strict=True):
        assert np.linalg.norm(pa.position - pb.position) < 1e-6
        assert np.abs(pa.rotation - pb.rotation).max() < 1e-9


def test_the_replay_command_reports_no_pose_difference(
        stack: Stack, fetched: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
        ) -> None:
    capsys.readouterr()
    assert cli(stack, "replay", "--recording", str(fetched), "--out", str(tmp_path / "r")) == 0
    assert "largest pose difference to the recording" in capsys.readouterr().out
    diff = json.loads((tmp_path / "r" / "track.json").read_text())["pose_difference"]
    assert diff["frames"] == FRAMES and diff["missing"] == 0
    assert diff["position_mm"] < 1e-5  # against poses.tum's 9 significant digits


def test_a_recording_is_submitted_as_a_qa_job_as_it_is(
        stack: Stack, fetched: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert cli(stack, "jobs", "submit", "--recording", str(fetched)) == 0
    job_id = capsys.readouterr().out.strip()
    job = httpx.get(f"{stack.rest}/v1/jobs/{job_id}", headers=HEADERS).json()
    assert (job["status"], job["patient_id"], job["method"], job["map_version"]) == \
        ("queued", PATIENT, "navigator", 1)
    case = stack.workdir / "data" / "jobs" / job_id / "case"
    assert (case / "video.mp4").read_bytes() == (fetched / "video.mp4").read_bytes()
    assert read_camera(case / "camera.json") == read_camera(fetched / "camera.json")


def test_an_unknown_recording_is_404_and_no_token_is_401(
        stack: Stack, recorded: tuple[TrackOutcome, str]) -> None:
    unknown = "0" * 32
    r = httpx.get(f"{stack.rest}/v1/recordings/{unknown}", headers=HEADERS)
    assert r.status_code == 404 and unknown in r.json()["detail"]
    r = httpx.get(f"{stack.rest}/v1/recordings/{unknown}/archive", headers=HEADERS)
    assert r.status_code == 404
    r = httpx.get(f"{stack.rest}/v1/recordings/..%2Fjobs", headers=HEADERS)
    assert r.status_code in (404, 422)
    for path in ("", f"/{recorded[1]}", f"/{recorded[1]}/archive"):
        assert httpx.get(f"{stack.rest}/v1/recordings{path}").status_code == 401
    assert httpx.delete(f"{stack.rest}/v1/recordings/{recorded[1]}").status_code == 401


def test_a_tiny_quota_stops_the_recording_and_tracking_goes_on(
        stack: Stack, tracking_case: Path, frames: list[np.ndarray], fetched: Path,
        tmp_path: Path) -> None:
    static = sum((fetched / n).stat().st_size for n in
                 ("airway.ply", "centerline.json", "camera.json", "recording.json"))
    per_frame = (fetched / FRAMES_BIN).stat().st_size / FRAMES
    quota_mb = (static + 2.5 * per_frame) / (1024 * 1024)  # room for two frames
    ports = {"grpc": free_port(), "rest": free_port()}
    env = dict(stack.env(), BREATHVL_GRPC_PORT=str(ports["grpc"]),
               BREATHVL_REST_PORT=str(ports["rest"]),
               BREATHVL_DATA_DIR=str(tmp_path / "data"),
               BREATHVL_RECORDING_QUOTA_MB=f"{quota_mb:.6f}")
    gw = ServiceProcess("gateway", env, tmp_path / "logs",
                        grpc_target=f"127.0.0.1:{ports['grpc']}",
                        http_url=f"http://127.0.0.1:{ports['rest']}/healthz").start()
    try:
        out, rid = run(f"127.0.0.1:{ports['grpc']}", config(tracking_case), frames[:10])
        assert out.error is None and rid is not None
        assert len(out.collector.poses) == 10 and not out.collector.errors
        notes = [s["message"] for s in out.collector.statuses if "quota" in s["message"]]
        assert len(notes) == 1 and f"recording {rid} stopped after 2 frames" in notes[0]
        listed = httpx.get(f"http://127.0.0.1:{ports['rest']}/v1/recordings/{rid}",
                           headers=HEADERS).json()
        assert listed["state"] == "stopped" and listed["frames"] == 2
        assert "quota" in listed["stop_reason"]
        assert sum(listed["files"].values()) <= quota_mb * 1024 * 1024 + 64 * 1024
    finally:
        gw.stop()


def test_a_deleted_recording_is_gone(stack: Stack, recorded: tuple[TrackOutcome, str],
                                     fetched: Path) -> None:
    rid = recorded[1]
    assert cli(stack, "recordings", "delete", rid) == 0
    assert httpx.get(f"{stack.rest}/v1/recordings/{rid}", headers=HEADERS).status_code == 404
    listed = httpx.get(f"{stack.rest}/v1/recordings", headers=HEADERS).json()["recordings"]
    assert rid not in [r["recording_id"] for r in listed]
