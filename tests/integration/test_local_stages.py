"""``BREATHVL_STAGES=local``: the gateway perceives and registers in its own process
(services/gateway/local_stages.py), with no perception or registration service
running, and gives the poses ``breathvl track`` gives: the same stages as the remote
services, which test_track_stream.py holds to the library too.

One stack for the module: redis-server, the vlm service and a gateway with local
stages; the shared phantom case (seed 11, 45 frames).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from breathvl.io.case import read_camera
from breathvl.io.video import read_frames
from breathvl_wire.v1 import common_pb2, tracking_pb2, tracking_pb2_grpc
from services.common import wire
from tests.stack.compare import assert_poses_are_breathvl_tracks
from tests.stack.services import TOKEN, Stack, start_stack

pytestmark = pytest.mark.slow
PATIENT = "phantom-11"
AUTH = (("authorization", f"Bearer {TOKEN}"),)


@pytest.fixture(scope="module")
def stack(tracking_case: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = start_stack(tmp_path_factory.mktemp("stack"), names=("vlm",))
    try:
        gateway = s.service("gateway")
        gateway.env = dict(gateway.env, BREATHVL_STAGES="local")
        gateway.start()
        s.put_case_map(PATIENT, tracking_case)
        yield s
    finally:
        s.stop()


def _requests(case: Path, method: str, **options: object) -> list[tracking_pb2.TrackRequest]:
    k, fps = read_camera(case / "camera.json")
    reqs = [tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=PATIENT, camera=wire.intrinsics_to_proto(k), fps=fps, method=method,
        options=tracking_pb2.SessionOptions(semantic_schedule="replay", backpressure="wait",
                                            **options)))]  # type: ignore[arg-type]
    for i, f in enumerate(read_frames(case / "video.mp4")):
        reqs.append(tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
            image=wire.encode_image(np.asarray(f), "png"), index=i, timestamp=i / fps)))
    return reqs


def _track(stack: Stack, requests: list[tracking_pb2.TrackRequest]
           ) -> list[tracking_pb2.TrackResponse]:
    with grpc.insecure_channel(stack.gateway) as ch:
        return list(tracking_pb2_grpc.TrackerStub(ch).Track(iter(requests), metadata=AUTH,
                                                            timeout=300))


@pytest.mark.parametrize("method", ["navigator", "breath-vl"])
def test_local_stages_give_the_poses_of_breathvl_track(stack: Stack, tracking_case: Path,
                                                       tmp_path: Path, method: str) -> None:
    responses = _track(stack, _requests(tracking_case, method))
    poses = [r.pose for r in responses if r.WhichOneof("response") == "pose"]
    errors = [r.error for r in responses if r.WhichOneof("response") == "error"]
    assert len(poses) == len(list(read_frames(tracking_case / "video.mp4"))), errors
    records = assert_poses_are_breathvl_tracks(poses, tracking_case, tmp_path / "lib", method)
    assert sum(p.semantic_valid for p in poses) == sum(r["semantic_valid"] for r in records)


def test_the_gateway_is_ready_without_perception_and_registration_services(
        stack: Stack) -> None:
    r = httpx.get(f"{stack.rest}/readyz", timeout=10)
    assert r.status_code == 200, r.text
    assert "perception" not in r.text and "registration" not in r.text


def test_a_field_of_view_too_small_for_the_depth_grid_is_refused_naming_it(
        stack: Stack, tracking_case: Path) -> None:
    reqs = _requests(tracking_case, "fam")[:2]
    reqs[0].open.optics.CopyFrom(common_pb2.ScopeOptics(fov=common_pb2.FieldOfView(
        kind="circle", circle=common_pb2.FovCircle(cx=100, cy=100, r=3))))
    with pytest.raises(grpc.RpcError) as e:
        _track(stack, reqs)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "optics.fov: the field of view leaves fewer than 4 cells of the 24x24 depth grid" \
        in (e.value.details() or "")
