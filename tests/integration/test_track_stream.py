"""The ``Track`` stream end to end: redis-server, the perception, registration and
vlm services and the gateway as real processes on loopback.

One phantom case (seed 11, 45 frames, no degradations) and one stack for the module;
the last tests make of it a real scope's recording (side by side, vignetted, a
circular field of view: camera.json's optics) and track it with the optics.
"""

from __future__ import annotations

import queue
import shutil
import threading
import time
from collections.abc import Iterator
from itertools import islice
from pathlib import Path

import grpc
import numpy as np
import pytest

from breathvl.io.case import read_camera, read_scope
from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting, write_optics
from breathvl.io.tum import read_tum
from breathvl.io.video import read_frames, write_video
from breathvl.tracking.run import TrackOptions, track_case
from breathvl.tracking.start import StartHint
from breathvl.tracking.status import FrameState, FrameStatus
from breathvl_wire.v1 import common_pb2, tracking_pb2, tracking_pb2_grpc
from services.common import wire
from tests.stack.compare import assert_poses_are_breathvl_tracks
from tests.stack.services import TOKEN, Stack, running_stack

pytestmark = pytest.mark.slow
FRAMES = 45
PATIENT = "phantom-11"
AUTH = (("authorization", f"Bearer {TOKEN}"),)


@pytest.fixture(scope="module")
def case_dir(tracking_case: Path) -> Path:
    return tracking_case


@pytest.fixture(scope="module")
def stack(case_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with running_stack(tmp_path_factory.mktemp("stack"), {PATIENT: case_dir}) as s:
        yield s


@pytest.fixture(scope="module")
def frames(case_dir: Path) -> list[np.ndarray]:
    return list(read_frames(case_dir / "video.mp4"))


def open_request(case_dir: Path, patient: str = PATIENT, **options: object
                 ) -> tracking_pb2.TrackRequest:
    k, fps = read_camera(case_dir / "camera.json")
    return tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=patient, camera=wire.intrinsics_to_proto(k), fps=fps, method="breath-vl",
        options=tracking_pb2.SessionOptions(**options)))  # type: ignore[arg-type]


def frame_request(frame: np.ndarray, index: int, fmt: str = "raw",
                  fps: float = 15.0) -> tracking_pb2.TrackRequest:
    return tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
        image=wire.encode_image(frame, fmt), index=index, timestamp=index / fps))


def track(stack: Stack, requests: Iterator[tracking_pb2.TrackRequest] | list[tracking_pb2.TrackRequest],
          metadata: tuple[tuple[str, str], ...] = AUTH) -> list[tracking_pb2.TrackResponse]:
    with grpc.insecure_channel(stack.gateway) as ch:
        stub = tracking_pb2_grpc.TrackerStub(ch)
        return list(stub.Track(iter(requests), metadata=metadata, timeout=300))


def kinds(responses: list[tracking_pb2.TrackResponse], kind: str) -> list:
    return [getattr(r, kind) for r in responses if r.WhichOneof("response") == kind]


def _mean_error_mm(poses: list, gt: list) -> float:
    return float(np.mean([np.linalg.norm(p.position - g.position) for p, g in zip(poses, gt,
                                                                                strict=True)]))


def test_replay_stream_tracks_as_accurately_as_the_library(
        stack: Stack, case_dir: Path, frames: list[np.ndarray], tmp_path: Path) -> None:
    """Lossless frames, the replay schedule, every frame tracked: the poses through
    the services are as accurate as ``breathvl track``'s on the same case. (Poses
    carry their rotation matrix, so the two agree exactly, docs/stack.md; this test
    asks for the accuracy and the stream's contract, and
    test_a_real_scopes_optics_give_the_poses_of_breathvl_track for the equality.)"""
    requests = [open_request(case_dir, semantic_schedule="replay", backpressure="wait")]
    requests += [frame_request(f, i, "png") for i, f in enumerate(frames)]
    responses = track(stack, requests)
    poses = kinds(responses, "pose")
    assert [p.frame for p in poses] == list(range(FRAMES))
    statuses = kinds(responses, "status")
    assert statuses[0].state == "ready" and statuses[-1].state == "closed"
    assert statuses[-1].frames_tracked == FRAMES and statuses[-1].frames_dropped == 0
    proposals = kinds(responses, "proposal")
    assert proposals, "the semantic loop answered"
    # the atlas's whole posterior crosses the vlm service and the gateway
    answered = [p for p in proposals if not p.rejected]
    assert answered and all(p.has_branch_posterior and p.branch_posterior for p in answered)
    assert all(p.branch_posterior[p.branch] > 0 for p in answered if p.branch in p.branch_posterior)
    assert sum(p.semantic_valid for p in poses) >= 3
    # breath-vl does not estimate its reliability: no state, the numbers absent
    assert all(p.tracking_state == "" and not p.HasField("confidence")
               and not p.HasField("position_spread_mm") for p in poses)
    track_case(case_dir, tmp_path / "lib", TrackOptions(method="breath-vl"))
    _, expected = read_tum(tmp_path / "lib" / "poses.tum")
    _, gt = read_tum(case_dir / "poses_gt.tum")
    got = [wire.pose_from_proto(p.pose) for p in poses]
    lib_error, svc_error = _mean_error_mm(expected, gt), _mean_error_mm(got, gt)
    assert svc_error <= 1.25 * lib_error + 1.0, (svc_error, lib_error)
    # the first frame starts from the same initial pose: the same registration
    np.testing.assert_allclose(got[0].position, expected[0].position, atol=1e-3)
    assert {"perception", "registration", "frame", "gateway"} <= set(poses[5].latency_ms)


def test_live_jpeg_stream_one_pose_per_frame(stack: Stack, case_dir: Path,
                                             frames: list[np.ndarray]) -> None:
    requests = [open_request(case_dir)] + [frame_request(f, i, "jpeg") for i, f in enumerate(frames)]
    responses = track(stack, requests)
    poses = kinds(responses, "pose")
    errors = kinds(responses, "error")
    # the client sent as fast as it could: every frame is tracked or dropped, in order
    assert sorted([p.frame for p in poses] + [e.frame for e in errors]) == list(range(FRAMES))
    assert all(e.code == "FRAME_DROPPED" for e in errors)
    assert [p.frame for p in poses] == sorted(p.frame for p in poses)
    last = kinds(responses, "status")[-1]
    assert last.frames_tracked == len(poses) and last.frames_dropped == len(errors)
    for p in poses:
        q = p.pose.orientation
        assert abs(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2 - 1.0) < 1e-9
        assert p.branch


def paced(requests: list[tracking_pb2.TrackRequest], gap_s: float,
          before: dict[int, threading.Event] | None = None) -> Iterator[tracking_pb2.TrackRequest]:
    """``requests`` one every ``gap_s`` s; before frame i, wait for ``before[i]``."""
    for r in requests:
        if r.WhichOneof("request") == "frame" and before and r.frame.index in before:
            before[r.frame.index].wait(120)
        yield r
        time.sleep(gap_s)


def test_bad_frames_get_errors_and_the_stream_goes_on(stack: Stack, case_dir: Path,
                                                      frames: list[np.ndarray]) -> None:
    reqs = [open_request(case_dir, semantic_schedule="replay", backpressure="wait"), frame_request(frames[0], 0)]
    reqs.append(tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
        image=common_pb2.Image(encoded=b"\xff\xd8 not a jpeg"), index=1)))
    reqs.append(frame_request(np.zeros((50, 60, 3), np.uint8), 2))  # wrong size
    reqs.append(tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
        image=common_pb2.Image(raw=common_pb2.RawImage(height=200, width=200, rgb=b"xx")),
        index=3)))
    reqs.append(frame_request(frames[4], 4))
    reqs.append(frame_request(frames[4], 4))  # repeated index
    responses = track(stack, paced(reqs, 0.05))
    errors = {e.frame: e for e in kinds(responses, "error")}
    assert [p.frame for p in kinds(responses, "pose")] == [0, 4]
    assert "decodable" in errors[1].message
    assert "60x50" in errors[2].message or "size" in errors[2].message
    assert "RGB bytes" in errors[3].message
    assert all(e.code == "BAD_FRAME" for e in errors.values())
    assert kinds(responses, "status")[-1].frames_rejected == 4


@pytest.mark.parametrize("patient, code", [("nobody-here", grpc.StatusCode.NOT_FOUND),
                                           ("../etc/passwd", grpc.StatusCode.INVALID_ARGUMENT)])
def test_unknown_or_invalid_patient_ends_the_stream_with_a_status(
        stack: Stack, case_dir: Path, patient: str, code: grpc.StatusCode) -> None:
    with pytest.raises(grpc.RpcError) as err:
        track(stack, [open_request(case_dir, patient=patient)])
    assert err.value.code() == code
    assert "patient" in (err.value.details() or "")


def test_the_start_of_the_open_request_is_where_the_tracker_starts(
        stack: Stack, case_dir: Path, frames: list[np.ndarray], tmp_path: Path) -> None:
    start = StartHint(branch="RMB", insertion_depth=0.5)
    opened = open_request(case_dir, semantic_schedule="replay", backpressure="wait")
    opened.open.method = "fam"
    opened.open.start.CopyFrom(wire.start_to_proto(start))
    poses = kinds(track(stack, [opened, frame_request(frames[0], 0, "png")]), "pose")
    assert [p.frame for p in poses] == [0] and poses[0].branch == "RMB"
    track_case(case_dir, tmp_path / "lib", TrackOptions(method="fam", frames=1, start=start))
    _, expected = read_tum(tmp_path / "lib" / "poses.tum")
    # the same start, the same registration as breathvl track --start-branch
    np.testing.assert_allclose(wire.pose_from_proto(poses[0].pose).position,
                               expected[0].position, atol=1e-3)


@pytest.mark.parametrize("branch, depth, words", [
    ("RB99", 0.5, "start.branch: start branch 'RB99' is not in the map"),
    ("RMB", 1.5, r"start.branch: insertion_depth must be in [0, 1], got 1.5"),
])
def test_a_bad_start_ends_the_stream_naming_it(stack: Stack, case_dir: Path, branch: str,
                                               depth: float, words: str) -> None:
    opened = open_request(case_dir)
    opened.open.start.branch.CopyFrom(tracking_pb2.BranchStart(branch=branch,
                                                               insertion_depth=depth))
    with pytest.raises(grpc.RpcError) as err:
        track(stack, [opened])
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert words in (err.value.details() or "")


def test_the_stream_needs_the_api_token(stack: Stack, case_dir: Path) -> None:
    for metadata in ((), (("authorization", "Bearer wrong-token-wrong-token"),)):
        with pytest.raises(grpc.RpcError) as err:
            track(stack, [open_request(case_dir)], metadata=metadata)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED


def _stream_with_events(stack: Stack, requests: list[tracking_pb2.TrackRequest],
                        gap_s: float, before: dict[int, threading.Event],
                        seen: queue.Queue[tracking_pb2.TrackResponse]) -> threading.Thread:
    def run() -> None:
        with grpc.insecure_channel(stack.gateway) as ch:
            for r in tracking_pb2_grpc.TrackerStub(ch).Track(paced(requests, gap_s, before),
                                                             metadata=AUTH, timeout=300):
                seen.put(r)
        seen.put(None)  # type: ignore[arg-type]

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def _collect_until(seen: queue.Queue, stop: threading.Event | None = None,
                   frame: int | None = None) -> list[tracking_pb2.TrackResponse]:
    out = []
    while True:
        r = seen.get(timeout=300)
        if r is None:
            return out
        out.append(r)
        if frame is not None and r.WhichOneof("response") == "pose" and r.pose.frame >= frame:
            return out


def _propose_once(stack: Stack, case_dir: Path, frame: np.ndarray) -> None:
    from breathvl_wire.v1 import semantic_pb2, semantic_pb2_grpc

    k, _ = read_camera(case_dir / "camera.json")
    with grpc.insecure_channel(f"127.0.0.1:{stack.ports['vlm']}") as ch:
        semantic_pb2_grpc.SemanticStub(ch).Propose(semantic_pb2.ProposeRequest(
            map=common_pb2.MapRef(patient_id=PATIENT), camera=wire.intrinsics_to_proto(k),
            image=wire.encode_image(frame), frame=0), timeout=120)


def test_vlm_down_tracking_goes_on_and_proposals_resume(stack: Stack, case_dir: Path,
                                                        frames: list[np.ndarray]) -> None:
    # backpressure "wait": every frame is tracked however loaded the machine is
    reqs = [open_request(case_dir, backpressure="wait")]
    reqs += [frame_request(f, i) for i, f in enumerate(frames)]
    go_down, back_up = threading.Event(), threading.Event()
    seen: queue.Queue = queue.Queue()
    # the patient's atlas is built before the stream (by an earlier test, or here), so
    # that the first 15 frames see proposals however long building it takes
    _propose_once(stack, case_dir, frames[0])
    thread = _stream_with_events(stack, reqs, 0.12, {15: go_down, 30: back_up}, seen)
    before = _collect_until(seen, frame=14)
    assert kinds(before, "proposal"), "proposals arrive while the vlm service runs"
    stack.service("vlm").kill()
    go_down.set()
    during = _collect_until(seen, frame=29)
    stack.service("vlm").start()
    # the restarted service builds the patient's atlas (seconds) on its first call;
    # make that call here so that the remaining 15 frames can see proposals again
    _propose_once(stack, case_dir, frames[0])
    back_up.set()
    after = _collect_until(seen)
    thread.join(60)
    down = [s for s in kinds(during, "status") if not s.semantic_available]
    assert down and "semantic service unavailable" in down[0].message
    assert len(kinds(during, "pose")) == 15, "tracking went on without the vlm service"
    assert any(s.semantic_available for s in kinds(after, "status"))
    assert kinds(after, "proposal"), "proposals resumed when the vlm service came back"
    assert len(kinds(before + during + after, "pose")) == FRAMES


def test_registration_restart_the_session_goes_on(stack: Stack, case_dir: Path,
                                                  frames: list[np.ndarray]) -> None:
    reqs = [open_request(case_dir, backpressure="wait")]
    reqs += [frame_request(f, i) for i, f in enumerate(frames)]
    restart = threading.Event()
    seen: queue.Queue = queue.Queue()
    thread = _stream_with_events(stack, reqs, 0.05, {20: restart}, seen)
    _collect_until(seen, frame=19)
    stack.service("registration").stop()
    stack.service("registration").start()
    restart.set()
    rest = _collect_until(seen)
    thread.join(60)
    poses = kinds(rest, "pose")
    assert [p.frame for p in poses] == list(range(20, FRAMES))
    assert all(FrameStatus.parse(p.status).state in (FrameState.OK, FrameState.HELD)
               for p in poses)
    assert poses[-1].status == "ok", "registration answers again after its restart"


# ---- a real scope's optics ----------------------------------------------------------
SCOPE_FRAMES = 8
CROP = (24, 8, 200, 200)  # the scope's view in a 432x216 side-by-side recording


@pytest.fixture(scope="module")
def scope_case(case_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The phantom case as a real scope records it: its 200x200 frames vignetted
    (the profile in camera.json), black outside a circular field of view, at
    ``CROP`` in a 432x216 recording whose right part shows something else."""
    case = tmp_path_factory.mktemp("scope_case")
    for name in ("airway.ply", "centerline.json", "camera.json"):
        shutil.copy(case_dir / name, case / name)
    fov = FieldOfView("circle", circle=(100.0, 100.0, 92.0))
    vignetting = Vignetting(centre=(100.0, 100.0), radii=(0.0, 50.0, 100.0, 142.0),
                            gain=(1.0, 0.9, 0.7, 0.5), frames=30)
    gain, inside = vignetting.gain_map(200, 200)[..., None], fov.mask(200, 200)
    x, y, w, h = CROP
    recorded = []
    for f in islice(read_frames(case_dir / "video.mp4"), SCOPE_FRAMES):
        view = (f * gain).astype(np.uint8)
        view[~inside] = 0
        frame = np.full((216, 432, 3), 90, np.uint8)
        frame[y:y + h, x:x + w] = view
        recorded.append(frame)
    write_video(case / "video.mp4", recorded, 15.0, 432, 216)
    write_optics(case / "camera.json", ScopeOptics(crop=CROP, fov=fov, vignetting=vignetting))
    return case


def scope_open(case: Path, method: str = "navigator", **optics_fields: object
               ) -> tracking_pb2.TrackRequest:
    """The OpenSession of ``case`` with its camera.json's optics (``optics_fields``
    replace parts of them)."""
    k, fps, optics = read_scope(case / "camera.json")
    assert optics is not None
    msg = wire.optics_to_proto(optics, k.width, k.height)
    for name, value in optics_fields.items():
        getattr(msg, name).CopyFrom(value)
    return tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=PATIENT, camera=wire.intrinsics_to_proto(k), fps=fps, method=method,
        options=tracking_pb2.SessionOptions(semantic_schedule="replay", backpressure="wait"),
        optics=msg))


def test_a_real_scopes_optics_give_the_poses_of_breathvl_track(
        stack: Stack, scope_case: Path, tmp_path: Path) -> None:
    """The frames as recorded (PNG) and camera.json's optics in OpenSession: the
    gateway crops, the services apply the field of view and the vignetting, and the
    poses and costs are ``breathvl track``'s on the same case folder."""
    from breathvl_wire.v1 import semantic_pb2, semantic_pb2_grpc
    from services.gateway.camera import SessionCamera

    recorded = list(read_frames(scope_case / "video.mp4"))
    opened = scope_open(scope_case)
    k = wire.intrinsics_from_proto(opened.open.camera)
    camera = SessionCamera.of(k, wire.optics_from_proto(opened.open.optics, k.width, k.height))
    # the vlm service builds the atlas for these optics (seconds) before the stream,
    # so that no proposal of the replay schedule waits past its deadline
    with grpc.insecure_channel(f"127.0.0.1:{stack.ports['vlm']}") as ch:
        semantic_pb2_grpc.SemanticStub(ch).Prepare(semantic_pb2.PrepareRequest(
            map=common_pb2.MapRef(patient_id=PATIENT),
            camera=camera.working_message, **camera.optics_fields), timeout=120)
    requests = [opened] + [frame_request(f, i, "png") for i, f in enumerate(recorded)]
    responses = track(stack, requests)
    poses = kinds(responses, "pose")
    assert [p.frame for p in poses] == list(range(SCOPE_FRAMES)), kinds(responses, "error")
    records = assert_poses_are_breathvl_tracks(poses, scope_case, tmp_path / "lib",
                                               "navigator")
    # the proposals too: the atlas samples the field of view only, in both
    proposals, pending = {}, None
    for r in responses:
        if r.WhichOneof("response") == "proposal":
            pending = r.proposal
        elif r.WhichOneof("response") == "pose" and pending is not None:
            proposals[r.pose.frame], pending = wire.proposal_to_dict(pending), None
    expected_proposals = {rec["frame"]: rec["proposal"] for rec in records if rec["proposal"]}
    assert proposals.keys() == expected_proposals.keys() and proposals
    for frame, proposal in proposals.items():
        want_p = expected_proposals[frame]
        assert proposal["branch"] == want_p["branch"]
        assert proposal["branch_posterior"] == pytest.approx(want_p["branch_posterior"],
                                                             rel=1e-9, abs=1e-12)
    assert kinds(responses, "status")[-1].frames_rejected == 0


@pytest.mark.parametrize("fields, words", [
    ({"crop": common_pb2.PixelRect(x=24, y=8, width=100, height=200)},
     "optics.crop: the crop is 100x200 px but the camera 200x200"),
    ({"fov": common_pb2.FieldOfView(kind="polygon", points=[common_pb2.Vec2(x=1, y=1)])},
     "optics.fov.points: a polygonal field of view needs 3"),
    ({"fov": common_pb2.FieldOfView(kind="circle", circle=common_pb2.FovCircle(cx=100, cy=100,
                                                                              r=3))},
     "optics.fov: the field of view leaves fewer than 4 cells of the 16x16 depth grid"),
    ({"vignetting": common_pb2.Vignetting(centre=common_pb2.Vec2(x=1, y=1), radii_px=[0, 9],
                                          gain=[1.0])},
     "optics.vignetting.gain: one gain per radius"),
])
def test_bad_optics_end_the_stream_naming_the_field(stack: Stack, scope_case: Path,
                                                     fields: dict[str, object],
                                                     words: str) -> None:
    with pytest.raises(grpc.RpcError) as err:
        track(stack, [scope_open(scope_case, **fields)])
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert words in (err.value.details() or "")


def test_a_frame_that_does_not_contain_the_crop_is_rejected_and_the_session_goes_on(
        stack: Stack, scope_case: Path) -> None:
    recorded = list(islice(read_frames(scope_case / "video.mp4"), 3))
    reqs = [scope_open(scope_case, method="fam"), frame_request(recorded[0], 0),
            frame_request(recorded[1][:, :200], 1, "png"),  # cut at the camera's width
            frame_request(recorded[2], 2)]
    responses = track(stack, reqs)
    errors = kinds(responses, "error")
    assert [p.frame for p in kinds(responses, "pose")] == [0, 2]
    assert [(e.frame, e.code) for e in errors] == [(1, "BAD_FRAME")]
    assert "frame is 200x216 px: it does not contain the optics' crop [24, 8, 200, 200]" \
        in errors[0].message
    assert kinds(responses, "status")[-1].frames_rejected == 1
