"""breathvl-client's Track loop against a fake in-process gRPC Tracker server.

The fake (``EchoTracker``) decodes every frame with the gateway's own decoder
(``services.common.wire.decode_image``), answers ``ready``, then one PoseUpdate per
frame whose position is (index, 2·index, 3) mm and whose orientation is a known
rotation, optionally a SemanticProposal before chosen frames, FrameErrors for
chosen frames, or a gRPC error status.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import grpc
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import FrameEstimate, read_jsonl, write_camera
from breathvl.io.tum import read_tum
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl_client import cli, connection
from breathvl_client.grpc_track import TrackConfig, TrackStream
from breathvl_client.results import TrackCollector
from breathvl_wire.v1 import common_pb2, tracking_pb2, tracking_pb2_grpc
from services.common import wire

TOKEN = "test-token-0123456789"
W, H = 32, 24
ROT = Rotation.from_euler("xyz", [0.3, -0.2, 0.1])


def echo_pose(index: int) -> Pose:
    return Pose(ROT.as_matrix(), np.array([float(index), 2.0 * index, 3.0]))


def proposal_for(index: int) -> SemanticProposal:
    return SemanticProposal(branch="RMB", insertion_depth=0.25,
                            landmarks=(ProposedLandmark("RUL", 10.5, 4.0),),
                            description="carina ahead", confidence=0.8, frame=index - 1,
                            latency_ms=12.5, backend="atlas", rejected=None,
                            branch_posterior={"RMB": 0.8, "Trachea": 0.15, "RUL": 0.05})


def quality_for(index: int) -> TrackingQuality:
    """The fake's tracking quality: lost on frames 0 and 1, then tracking."""
    if index < 2:
        return TrackingQuality(TrackingState.LOST, 0.1, 30.0 - index)
    return TrackingQuality(TrackingState.TRACKING, 0.9, 1.5)


class EchoTracker(tracking_pb2_grpc.TrackerServicer):
    """Answers every frame with a pose (after ``delay_s``), in order.

    Attributes after a stream: ``open`` (the OpenSession), ``metadata``, ``frames``
    (index, timestamp, decoded RGB, monotonic receipt time), ``max_pending``
    (most frames received and not yet answered at any time).
    """

    def __init__(self, delay_s: float = 0.0, proposals_before: tuple[int, ...] = (),
                 error_frames: tuple[int, ...] = (), abort_open: grpc.StatusCode | None = None,
                 abort_after: int | None = None, semantic_off_at: int | None = None,
                 with_quality: bool = False, orientation: str = "RAS") -> None:
        self.delay_s = delay_s
        self.proposals_before = proposals_before
        self.error_frames = error_frames
        self.abort_open = abort_open
        self.abort_after = abort_after
        self.semantic_off_at = semantic_off_at
        self.with_quality = with_quality
        self.orientation = orientation
        self.open: tracking_pb2.OpenSession | None = None
        self.metadata: dict[str, Any] = {}
        self.frames: list[tuple[int, float, np.ndarray, float]] = []
        self.max_pending = 0
        self._lock = threading.Lock()
        self._received = 0
        self._answered = 0

    def Track(self, request_iterator: Iterator[tracking_pb2.TrackRequest],  # noqa: N802
              context: grpc.ServicerContext) -> Iterator[tracking_pb2.TrackResponse]:
        self.metadata = dict(context.invocation_metadata())
        first = next(request_iterator)
        self.open = first.open
        if self.abort_open is not None:
            context.abort(self.abort_open, f"unknown patient {first.open.patient_id}")
        yield tracking_pb2.TrackResponse(status=tracking_pb2.SessionStatus(
            session_id="s-1", state="ready", semantic_available=True, method="breath-vl",
            map_orientation=self.orientation))
        inbox: queue.Queue[tracking_pb2.TrackRequest | None] = queue.Queue()

        def read() -> None:
            try:
                for req in request_iterator:
                    with self._lock:
                        self._received += 1
                        self.max_pending = max(self.max_pending,
                                               self._received - self._answered)
                    inbox.put(req)
            except grpc.RpcError:
                pass  # the client cancelled
            finally:
                inbox.put(None)

        threading.Thread(target=read, daemon=True).start()
        n = 0
        while (req := inbox.get()) is not None:
            f = req.frame
            rgb = wire.decode_image(f.image)
            self.frames.append((int(f.index), f.timestamp, rgb, time.monotonic()))
            if self.delay_s:
                time.sleep(self.delay_s)
            if self.abort_after is not None and n == self.abort_after:
                context.abort(grpc.StatusCode.INTERNAL, "registration service crashed")
            if self.semantic_off_at is not None and f.index == self.semantic_off_at:
                yield tracking_pb2.TrackResponse(status=tracking_pb2.SessionStatus(
                    session_id="s-1", state="tracking", semantic_available=False,
                    message="vlm service unavailable"))
            if f.index in self.proposals_before:
                yield tracking_pb2.TrackResponse(
                    proposal=wire.proposal_to_proto(proposal_for(int(f.index))))
            with self._lock:
                self._answered += 1
            if f.index in self.error_frames:
                yield tracking_pb2.TrackResponse(error=tracking_pb2.FrameError(
                    frame=f.index, code="BAD_FRAME", message="frame is not decodable"))
            else:
                yield tracking_pb2.TrackResponse(pose=tracking_pb2.PoseUpdate(
                    frame=f.index, timestamp=f.timestamp,
                    pose=wire.pose_to_proto(echo_pose(int(f.index))),
                    branch="Trachea" if f.index < 3 else "RMB", insertion_depth=0.1 * f.index,
                    semantic_valid=f.index in self.proposals_before, cost=0.5,
                    latency_ms={"perception": 2.0, "registration": 10.0 + f.index,
                                "frame": 13.0, "gateway": 14.0},
                    status="ok",
                    landmarks=[common_pb2.Landmark(name="LMB", x=3.5, y=4.5, visibility=0.9,
                                                   source="lumen")],
                    **wire.quality_fields(quality_for(int(f.index)) if self.with_quality
                                          else None)))
            n += 1
        yield tracking_pb2.TrackResponse(status=tracking_pb2.SessionStatus(
            session_id="s-1", state="closed", semantic_available=True,
            frames_tracked=n - len(self.error_frames)))


def frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8) for _ in range(n)]


def camera() -> Intrinsics:
    return Intrinsics(fx=20.0, fy=21.0, cx=16.0, cy=12.0, width=W, height=H,
                      distortion=(0.1, -0.01, 0.0, 0.0, 0.001))


def run_stream(target: str, cfg: TrackConfig, video: list[np.ndarray]) -> Any:
    with grpc.insecure_channel(target) as ch:
        return TrackStream(ch, cfg, video, [("authorization", f"Bearer {TOKEN}")]).run()


def test_open_message_carries_patient_camera_fps_method_and_options(tracker_server: Any) -> None:
    server = EchoTracker()
    cfg = TrackConfig(patient_id="P-1", camera=camera(), fps=15.0, method="fam",
                      map_version=3, schedule="replay", image_format="raw", fast=True,
                      max_pending_frames=3)
    run_stream(tracker_server(server), cfg, frames(2))
    o = server.open
    assert o is not None
    assert (o.patient_id, o.map_version, o.fps, o.method) == ("P-1", 3, 15.0, "fam")
    assert (o.camera.fx, o.camera.fy, o.camera.cx, o.camera.cy) == (20.0, 21.0, 16.0, 12.0)
    assert (o.camera.width, o.camera.height) == (W, H)
    assert list(o.camera.distortion) == pytest.approx([0.1, -0.01, 0.0, 0.0, 0.001])
    assert o.options.semantic_schedule == "replay" and o.options.max_pending_frames == 3
    assert o.options.backpressure == "wait"  # --fast: every frame tracked, none dropped
    assert server.metadata["authorization"] == f"Bearer {TOKEN}"


@pytest.mark.parametrize("fmt", ["raw", "png"])
def test_frames_arrive_in_order_with_index_timestamp_and_exact_pixels(
        tracker_server: Any, fmt: str) -> None:
    server = EchoTracker()
    video = frames(5)
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=10.0, image_format=fmt, fast=True)
    out = run_stream(tracker_server(server), cfg, video)
    assert [f[0] for f in server.frames] == [0, 1, 2, 3, 4]
    assert [f[1] for f in server.frames] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    for (_, _, rgb, _), original in zip(server.frames, video, strict=True):
        np.testing.assert_array_equal(rgb, original)
    assert out.frames_sent == 5 and len(out.collector.poses) == 5 and out.error is None


def test_jpeg_frames_decode_to_nearly_the_same_pixels(tracker_server: Any) -> None:
    server = EchoTracker()
    smooth = [np.dstack([np.tile(np.linspace(0, 255, W, dtype=np.uint8), (H, 1))] * 3)]
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=10.0, image_format="jpeg", fast=True)
    run_stream(tracker_server(server), cfg, smooth)
    diff = np.abs(server.frames[0][2].astype(int) - smooth[0].astype(int))
    assert diff.mean() < 3.0


def test_paced_stream_sends_no_faster_than_the_video_frame_rate(tracker_server: Any) -> None:
    server = EchoTracker()
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=20.0, image_format="raw")
    with grpc.insecure_channel(tracker_server(server)) as ch:
        stream = TrackStream(ch, cfg, frames(9), [("authorization", f"Bearer {TOKEN}")])
        stream.run()
    assert server.open is not None and server.open.options.backpressure == "drop"
    assert stream.t_start is not None and len(server.frames) == 9
    # frame k leaves at t0 + k / 20 s (t0: the session ready), so it is received no
    # earlier (the server's clock is this process's; a late frame is no fault)
    for k, (_, _, _, received) in enumerate(server.frames):
        assert received - stream.t_start >= k / 20.0 - 0.002, k


def test_fast_stream_ignores_the_frame_rate(tracker_server: Any) -> None:
    server = EchoTracker()
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=0.1, image_format="raw", fast=True)
    t0 = time.monotonic()
    out = run_stream(tracker_server(server), cfg, frames(6))
    # paced at 0.1 frames/s the 6 frames would take 50 s
    assert time.monotonic() - t0 < 25.0
    assert len(out.collector.poses) == 6


@pytest.mark.parametrize("window", [1, 3])
def test_fast_stream_keeps_at_most_the_window_in_flight(tracker_server: Any, window: int) -> None:
    server = EchoTracker(delay_s=0.02)
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=10.0, image_format="raw", fast=True,
                      max_pending_frames=window)
    out = run_stream(tracker_server(server), cfg, frames(12))
    assert 1 <= server.max_pending <= window
    assert len(out.collector.poses) == 12


def test_proposal_is_attached_to_the_pose_that_follows_it(tracker_server: Any) -> None:
    server = EchoTracker(proposals_before=(2,))
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=10.0, image_format="raw", fast=True)
    out = run_stream(tracker_server(server), cfg, frames(4))
    recs = out.collector.frames
    assert [r["proposal"] is not None for r in recs] == [False, False, True, False]
    assert recs[2]["proposal"] == proposal_for(2).to_dict()
    assert out.collector.proposals == 1


# -- the command, end to end against the fake ---------------------------------------
def write_video(path: Path, n: int, fps: float = 10.0) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    for i in range(n):
        w.write(np.full((H, W, 3), 20 * i, np.uint8))
    w.release()


@pytest.fixture
def case_files(tmp_path: Path) -> tuple[Path, Path]:
    video, cam = tmp_path / "video.mp4", tmp_path / "camera.json"
    write_video(video, 6)
    write_camera(cam, camera(), fps=10.0)
    return video, cam


def track_args(target: str, video: Path, cam: Path, out: Path, *extra: str) -> list[str]:
    return ["--gateway", target, "--token", TOKEN, "track", "--patient", "demo-phantom",
            "--video", str(video), "--camera", str(cam), "--out", str(out), "--no-progress",
            *extra]


def test_track_command_writes_poses_frames_and_track_json(
        tracker_server: Any, case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    server = EchoTracker(proposals_before=(4,))
    out = tmp_path / "result"
    rc = cli.main(track_args(tracker_server(server), *case_files, out, "--fast",
                             "--schedule", "replay"))
    assert rc == 0, capsys.readouterr().err
    ts, poses = read_tum(out / "poses.tum")
    assert ts == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    for k, pose in enumerate(poses):
        np.testing.assert_allclose(pose.position, [k, 2 * k, 3], atol=1e-6)
        np.testing.assert_allclose(pose.rotation, ROT.as_matrix(), atol=1e-9)
    recs: list[FrameEstimate] = read_jsonl(out / "frames.jsonl", FrameEstimate)
    assert [r.frame for r in recs] == list(range(6))
    r4 = recs[4]
    assert (r4.branch, r4.status, r4.semantic_valid, r4.cost) == ("RMB", "ok", True, 0.5)
    assert r4.insertion_depth == pytest.approx(0.4)
    assert [(lm.name, lm.x, lm.y) for lm in r4.landmarks] == [("LMB", 3.5, 4.5)]
    assert r4.timing_ms == {"perception": 2.0, "registration": 14.0, "frame": 13.0,
                            "gateway": 14.0}
    assert r4.proposal == proposal_for(4).to_dict() and recs[3].proposal is None
    summary = json.loads((out / "track.json").read_text())
    assert summary["frames"] == 6 and summary["frames_sent"] == 6
    assert summary["frames_dropped"] == 0 and summary["errors"] == {}
    assert summary["proposals"] == 1 and summary["semantic_valid"] == 1
    assert summary["schedule"] == "replay" and summary["fast"] is True
    # registration latencies 10..15 ms: p50 12.5 (numpy's linear interpolation)
    assert summary["timing_ms"]["registration"]["p50"] == pytest.approx(12.5)
    assert summary["timing_ms"]["registration"]["max"] == pytest.approx(15.0)
    assert summary["timing_ms"]["roundtrip"]["p50"] > 0
    assert summary["fps"] > 0 and summary["fps_steady"] > 0
    assert summary["session"]["state"] == "closed"
    assert server.open is not None and server.open.patient_id == "demo-phantom"


def test_track_command_sends_the_start_and_writes_the_tracking_states(
        tracker_server: Any, case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    server = EchoTracker(with_quality=True, error_frames=(3,))
    out = tmp_path / "result"
    rc = cli.main(track_args(tracker_server(server), *case_files, out, "--fast",
                             "--start-branch", "RMB", "--start-depth", "0.25"))
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert server.open is not None and server.open.HasField("start")
    assert server.open.start.WhichOneof("start") == "branch"
    assert (server.open.start.branch.branch, server.open.start.branch.insertion_depth) == (
        "RMB", 0.25)
    recs: list[FrameEstimate] = read_jsonl(out / "frames.jsonl", FrameEstimate)
    assert [r.tracking_state for r in recs] == ["lost", "lost", "tracking", None, "tracking",
                                                "tracking"]  # frame 3: held by the client
    assert (recs[1].confidence, recs[1].position_spread_mm) == (0.1, 29.0)
    assert (recs[3].confidence, recs[3].position_spread_mm) == (None, None)
    summary = json.loads((out / "track.json").read_text())
    assert summary["tracking_states"] == {"tracking": 3, "uncertain": 0, "lost": 2}
    assert "frames per tracking state: tracking 3, uncertain 0, lost 2" in captured.out


def test_without_start_options_the_open_request_has_no_start(
        tracker_server: Any, case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    server = EchoTracker()
    out = tmp_path / "result"
    assert cli.main(track_args(tracker_server(server), *case_files, out, "--fast")) == 0
    assert server.open is not None and not server.open.HasField("start")
    assert json.loads((out / "track.json").read_text())["tracking_states"] is None
    recs: list[FrameEstimate] = read_jsonl(out / "frames.jsonl", FrameEstimate)
    assert all(r.tracking_state is None and r.confidence is None for r in recs)
    assert "tracking state" not in capsys.readouterr().out


def test_bad_start_options_are_usage_errors(case_files: tuple[Path, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(track_args("127.0.0.1:1", *case_files, tmp_path / "r", "--start-depth", "0.5"))
    assert rc == 2
    assert "--start-depth needs --start-branch" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # argparse: exit code 2
        cli.main(track_args("127.0.0.1:1", *case_files, tmp_path / "r", "--start-branch", "RMB",
                            "--start-depth", "1.5"))
    assert exit_.value.code == 2
    assert "must be in [0, 1], got 1.5" in capsys.readouterr().err


def test_a_camera_json_with_only_optics_is_one_line_naming_the_fix(
        case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    video, _ = case_files
    cam = tmp_path / "optics-only.json"
    cam.write_text(json.dumps({"optics": {"fov": {"kind": "full"}}}))
    assert cli.main(track_args("127.0.0.1:1", video, cam, tmp_path / "r")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("breathvl-client: error: ")
    assert "holds only a scope's optics block" in err and "--checkerboard" in err


def test_frame_errors_are_warned_counted_and_the_stream_goes_on(
        tracker_server: Any, case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    server = EchoTracker(error_frames=(1, 3), semantic_off_at=2)
    out = tmp_path / "result"
    rc = cli.main(track_args(tracker_server(server), *case_files, out, "--fast"))
    err = capsys.readouterr().err
    assert rc == 0
    assert "frame 1: BAD_FRAME: frame is not decodable" in err
    assert "frame 3: BAD_FRAME" in err
    assert "semantic proposals unavailable: vlm service unavailable" in err
    # one line per frame: frames 1 and 3 hold the pose of frames 0 and 2
    ts, poses = read_tum(out / "poses.tum")
    assert ts == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    held_from = {1: 0, 3: 2}
    for k, pose in enumerate(poses):
        j = held_from.get(k, k)
        np.testing.assert_allclose(pose.position, [j, 2 * j, 3], atol=1e-6)
    recs: list[FrameEstimate] = read_jsonl(out / "frames.jsonl", FrameEstimate)
    assert [r.status for r in recs] == ["ok", "held:bad-frame", "ok", "held:bad-frame",
                                        "ok", "ok"]
    assert (recs[3].branch, recs[3].cost, recs[3].landmarks) == ("Trachea", None, [])
    summary = json.loads((out / "track.json").read_text())
    assert summary["frames"] == 4 and summary["held_by_client"] == 2
    assert summary["frames_rejected"] == 2 and summary["errors"] == {"BAD_FRAME": 2}
    assert [e["frame"] for e in summary["frame_errors"]] == [1, 3]


def pose_response(k: int) -> tracking_pb2.TrackResponse:
    return tracking_pb2.TrackResponse(pose=tracking_pb2.PoseUpdate(
        frame=k, timestamp=k / 10, pose=wire.pose_to_proto(echo_pose(k)),
        branch="Trachea", status="ok"))


def drop_response(k: int) -> tracking_pb2.TrackResponse:
    return tracking_pb2.TrackResponse(error=tracking_pb2.FrameError(
        frame=k, code="FRAME_DROPPED", message="dropped"))


def test_result_is_in_frame_order_when_a_drop_is_answered_before_earlier_poses() -> None:
    from breathvl_client.results import TrackCollector

    c = TrackCollector()
    # frame 0 dropped (nothing to hold), frame 4 dropped while 2 and 3 were waiting
    c.add(drop_response(0), frame_timestamp=0.0)
    c.add(pose_response(1))
    c.add(drop_response(4), frame_timestamp=0.4)
    for k in (2, 3, 5):
        c.add(pose_response(k))
    ts, poses, recs = c.records()
    assert [r["frame"] for r in recs] == [1, 2, 3, 4, 5]
    assert ts == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert recs[3]["status"] == "held:frame-dropped"
    np.testing.assert_allclose(poses[3].position, echo_pose(3).position)
    assert c.dropped == 2 and c.rejected == 0


def test_session_refused_by_the_gateway_exits_2_with_its_message(
        tracker_server: Any, case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    server = EchoTracker(abort_open=grpc.StatusCode.NOT_FOUND)
    rc = cli.main(track_args(tracker_server(server), *case_files, tmp_path / "r"))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("breathvl-client: error: Track stream")
    assert "NOT_FOUND: unknown patient demo-phantom" in err[-1]
    assert not (tmp_path / "r" / "poses.tum").exists()


def test_stream_ending_with_a_server_error_exits_1_and_keeps_what_was_tracked(
        tracker_server: Any, case_files: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    server = EchoTracker(abort_after=3)
    out = tmp_path / "r"
    rc = cli.main(track_args(tracker_server(server), *case_files, out, "--fast",
                             "--max-pending", "1"))
    err = capsys.readouterr().err
    assert rc == 1 and "INTERNAL: registration service crashed" in err
    assert "Traceback" not in err
    ts, _ = read_tum(out / "poses.tum")
    assert len(ts) == 3
    summary = json.loads((out / "track.json").read_text())
    assert summary["stream_error"]["code"] == "INTERNAL"


def test_unreachable_gateway_exits_1(case_files: tuple[Path, Path], tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    from tests.stack.processes import free_port

    rc = cli.main(track_args(f"127.0.0.1:{free_port()}", *case_files, tmp_path / "r"))
    err = capsys.readouterr().err
    assert rc == 1 and "UNAVAILABLE" in err and "Traceback" not in err


def test_frames_option_limits_the_stream(tracker_server: Any, case_files: tuple[Path, Path],
                                         tmp_path: Path) -> None:
    server = EchoTracker()
    assert cli.main(track_args(tracker_server(server), *case_files, tmp_path / "r", "--fast",
                               "--frames", "2")) == 0
    assert [f[0] for f in server.frames] == [0, 1]


def test_video_of_another_size_than_the_camera_is_refused_before_streaming(
        tracker_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    video, cam = tmp_path / "v.mp4", tmp_path / "camera.json"
    write_video(video, 2)
    write_camera(cam, Intrinsics(fx=20, fy=20, cx=20, cy=15, width=40, height=30), fps=10.0)
    server = EchoTracker()
    rc = cli.main(track_args(tracker_server(server), video, cam, tmp_path / "r"))
    assert rc == 2
    assert "has 32x24 frames but the camera says 40x30" in capsys.readouterr().err
    assert server.open is None


def test_a_camera_with_scope_optics_sends_them_and_the_frames_as_recorded(
        tracker_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from breathvl.io.optics import FieldOfView, ScopeOptics, write_optics

    video, cam = tmp_path / "v.mp4", tmp_path / "camera.json"
    write_video(video, 3)  # 32x24: the scope's 20x16 view at (4, 2)
    write_camera(cam, Intrinsics(fx=20, fy=20, cx=10, cy=8, width=20, height=16), fps=10.0)
    optics = ScopeOptics(crop=(4, 2, 20, 16), fov=FieldOfView("circle", circle=(10, 8, 7.5)))
    write_optics(cam, optics)
    server = EchoTracker()
    assert cli.main(track_args(tracker_server(server), video, cam, tmp_path / "r",
                               "--fast")) == 0, capsys.readouterr().err
    assert server.open is not None and server.open.HasField("optics")
    assert wire.optics_from_proto(server.open.optics, 20, 16) == optics
    assert [f[2].shape for f in server.frames] == [(H, W, 3)] * 3  # not cropped here
    write_optics(cam, ScopeOptics(crop=(14, 2, 20, 16)))
    assert cli.main(track_args(tracker_server(EchoTracker()), video, cam, tmp_path / "r2")) == 2
    assert "32x24 frames, which do not contain the camera's optics crop [14, 2, 20, 16]" in \
        capsys.readouterr().err


def test_missing_token_is_a_usage_error(case_files: tuple[Path, Path], tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("BREATHVL_API_TOKEN", raising=False)
    monkeypatch.delenv("BREATHVL_API_TOKEN_FILE", raising=False)
    monkeypatch.chdir(tmp_path)
    # nor the token file of a `make up` run in this checkout
    monkeypatch.setattr(connection, "_checkout", lambda: None)
    video, cam = case_files
    rc = cli.main(["track", "--patient", "P", "--video", str(video), "--camera", str(cam),
                   "--out", str(tmp_path / "r")])
    assert rc == 2 and "no API token" in capsys.readouterr().err


def test_a_pose_with_an_unknown_tracking_state_is_a_bad_pose() -> None:
    c = TrackCollector()
    pose = wire.pose_to_proto(echo_pose(1))
    kind = c.add(tracking_pb2.TrackResponse(pose=tracking_pb2.PoseUpdate(
        frame=1, timestamp=0.1, pose=pose, tracking_state="found", confidence=0.5,
        position_spread_mm=1.0)))
    assert kind == "error" and not c.frames
    assert c.errors[0].code == "BAD_POSE" and "tracking_state" in c.errors[0].message
