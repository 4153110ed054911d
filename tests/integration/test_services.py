"""The internal services in process (their servicers on a loopback gRPC server) with
a real redis-server: the map store, error statuses, backend selection by
configuration, TLS."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import grpc
import numpy as np
import pytest
import redis

from breathvl import wire
from breathvl.airway.map import AirwayMap
from breathvl.errors import InvalidAirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.model_card import load_card
from breathvl.perception.shipped import shipped_model_path
from breathvl.semantic.backend import register_backend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal
from breathvl.v1 import (
    common_pb2,
    perception_pb2,
    perception_pb2_grpc,
    registration_pb2,
    registration_pb2_grpc,
    semantic_pb2,
    semantic_pb2_grpc,
)
from services.common.grpc_server import channel, start_server
from services.common.maps import MapStore
from services.common.patients import UnknownPatient
from services.perception.server import PerceptionServicer
from services.perception.settings import PerceptionSettings
from services.registration.server import RegistrationServicer
from services.registration.settings import RegistrationSettings
from services.vlm.server import SemanticServicer, UnknownBackendSetting
from services.vlm.settings import VlmSettings

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)


@pytest.fixture()
def store(redis_url: str) -> Iterator[MapStore]:
    client = redis.Redis.from_url(redis_url)
    client.flushdb()
    yield MapStore(client)


def test_map_store_versions_grow_and_survive_a_delete(store: MapStore,
                                                      small_map: AirwayMap) -> None:
    a = store.put("P1", small_map, "blob")
    b = store.put("P1", small_map, "blob")
    assert (a.version, b.version) == (1, 2)
    assert store.latest_version("P1") == 2 and store.resolve("P1", 1) == 1
    assert [i.version for i in store.versions("P1")] == [1, 2]
    amap, v = store.get("P1")
    assert v == 2 and len(amap.mesh.faces) == len(small_map.mesh.faces)
    assert store.patients() == ["P1"]
    assert store.delete("P1") == 2
    with pytest.raises(UnknownPatient):
        store.get("P1")
    assert store.put("P1", small_map, "blob").version == 3  # never reuses a version
    with pytest.raises(UnknownPatient, match="version 9"):
        store.resolve("P1", 9)


def test_map_store_refuses_a_corrupt_blob(store: MapStore, small_map: AirwayMap) -> None:
    store.put("P2", small_map, "blob")
    store.redis.set("breathvl:map:P2:v1", b"BREATHVL-garbage")
    with pytest.raises(InvalidAirwayMap):
        store.get("P2")


def _serve(add: object, name: str) -> tuple[object, grpc.Channel]:
    server = start_server("127.0.0.1", 0, add, [name])  # type: ignore[arg-type]
    return server, channel(f"127.0.0.1:{server.port}")


@contextmanager
def _perception(settings: PerceptionSettings) -> Iterator[perception_pb2_grpc.PerceptionStub]:
    """A perception server on a free loopback port, and a stub to it."""
    servicer = PerceptionServicer(settings)
    server, ch = _serve(lambda s: perception_pb2_grpc.add_PerceptionServicer_to_server(servicer, s),
                        "breathvl.v1.Perception")
    try:
        yield perception_pb2_grpc.PerceptionStub(ch)
    finally:
        server.stop()  # type: ignore[attr-defined]
        ch.close()


def _lumen_frame() -> np.ndarray:
    frame = np.full((64, 64, 3), 120, np.uint8)
    frame[24:40, 24:40] = 20  # a dark lumen
    return frame


def test_perception_serves_the_shipped_models_when_configured() -> None:
    """``shipped`` names the shipped models; by default neither is used (shading, lumens)."""
    with _perception(PerceptionSettings(depth_model="shipped", landmark_model="shipped")) as stub:
        res = stub.Perceive(perception_pb2.PerceiveRequest(
            image=wire.encode_image(_lumen_frame()), camera=wire.intrinsics_to_proto(K)),
            timeout=10)
        depth = wire.depth_from_proto(res.depth)
        assert res.depth_backend == "onnx"
        assert depth.shape == (64, 64) and (depth > 0).all()
        card = load_card(shipped_model_path("landmarks"), "landmarks")
        assert [m.name for m in res.landmarks] == list(card.output.names)
    default = PerceptionServicer(PerceptionSettings())
    assert default._landmarks is None
    assert default.perception_for(K).name == "shading"


def test_perception_answers_depth_and_refuses_a_wrong_size() -> None:
    frame = _lumen_frame()
    with _perception(PerceptionSettings()) as stub:
        res = stub.Perceive(perception_pb2.PerceiveRequest(
            image=wire.encode_image(frame), camera=wire.intrinsics_to_proto(K)), timeout=10)
        depth = wire.depth_from_proto(res.depth)
        assert depth.shape == (64, 64) and depth[32, 32] > depth[2, 2]
        assert res.depth_backend == "shading" and res.lumens
        with pytest.raises(grpc.RpcError) as err:
            stub.Perceive(perception_pb2.PerceiveRequest(
                image=wire.encode_image(frame[:50]), camera=wire.intrinsics_to_proto(K)),
                timeout=10)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "64x50" in (err.value.details() or "")


def test_registration_unknown_patient_is_not_found(store: MapStore, small_map: AirwayMap) -> None:
    servicer = RegistrationServicer(RegistrationSettings(), store)
    server, ch = _serve(
        lambda s: registration_pb2_grpc.add_RegistrationServicer_to_server(servicer, s),
        "breathvl.v1.Registration")
    try:
        stub = registration_pb2_grpc.RegistrationStub(ch)
        req = registration_pb2.RegisterRequest(
            map=common_pb2.MapRef(patient_id="nobody"), camera=wire.intrinsics_to_proto(K),
            depth=wire.depth_to_proto(np.ones((64, 64), np.float32)),
            initial=wire.pose_to_proto(Pose(np.eye(3), np.zeros(3))))
        with pytest.raises(grpc.RpcError) as err:
            stub.Register(req, timeout=10)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        store.put("P3", small_map, "blob")
        req.map.patient_id = "P3"
        req.depth.CopyFrom(wire.depth_to_proto(np.ones((10, 10), np.float32)))
        with pytest.raises(grpc.RpcError) as err:
            stub.Register(req, timeout=10)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "10x10" in (err.value.details() or "")
        assert stub.Prepare(common_pb2.MapRef(patient_id="P3"), timeout=30).map_version == 1
    finally:
        server.stop()  # type: ignore[attr-defined]
        ch.close()


class _Constant:
    """A test backend that always proposes the same branch."""

    name = "constant"

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, branch: str = "RMB") -> None:
        self.branch = branch

    def propose(self, frame: np.ndarray, frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        return SemanticProposal(self.branch, 0.5, (), f"context {context}", 0.9, frame_index,
                                0.1, self.name)


def test_the_vlm_service_uses_the_configured_backend(store: MapStore,
                                                     small_map: AirwayMap) -> None:
    register_backend("constant", _Constant)
    with pytest.raises(UnknownBackendSetting, match="known"):
        SemanticServicer(VlmSettings(semantic_backend="no-such-backend"), store)
    store.put("P4", small_map, "blob")
    req = semantic_pb2.ProposeRequest(
        map=common_pb2.MapRef(patient_id="P4"), camera=wire.intrinsics_to_proto(K),
        image=wire.encode_image(np.full((64, 64, 3), 100, np.uint8)), frame=7,
        has_context=True, context=common_pb2.MotionContext(branches=["Trachea"]))
    for backend, expect in (("constant", "constant"), ("openai", None)):
        servicer = SemanticServicer(VlmSettings(semantic_backend=backend), store)
        server, ch = _serve(lambda s, v=servicer: semantic_pb2_grpc.add_SemanticServicer_to_server(v, s),
                            "breathvl.v1.Semantic")
        try:
            stub = semantic_pb2_grpc.SemanticStub(ch)
            if expect is None:  # known but not available here: a clear refusal
                with pytest.raises(grpc.RpcError) as err:
                    stub.Propose(req, timeout=10)
                assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
                assert "openai" in (err.value.details() or "")
            else:
                res = stub.Propose(req, timeout=10)
                assert (res.backend, res.branch, res.frame) == (expect, "RMB", 7)
                assert "Trachea" in res.description
        finally:
            server.stop()  # type: ignore[attr-defined]
            ch.close()


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True)
    return cert, key


def test_tls_when_certificates_are_configured(tmp_path: Path) -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    cert, key = _self_signed(tmp_path)
    server = start_server("127.0.0.1", 0, lambda s: None, [], tls_cert=cert, tls_key=key)
    try:
        with channel(f"localhost:{server.port}", tls=True, ca=cert) as ch:
            res = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10)
            assert res.status == health_pb2.HealthCheckResponse.SERVING
        with channel(f"127.0.0.1:{server.port}") as plain:
            with pytest.raises(grpc.RpcError):
                health_pb2_grpc.HealthStub(plain).Check(health_pb2.HealthCheckRequest(), timeout=3)
    finally:
        server.stop()
    with pytest.raises(ValueError, match="both"):
        start_server("127.0.0.1", 0, lambda s: None, [], tls_cert=cert, tls_key=None)
