"""The internal services in process (their servicers on a loopback gRPC server) with
a real redis-server: the map store, error statuses, backend selection by
configuration, TLS."""

from __future__ import annotations

import math
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
import redis

from breathvl.airway.map import AirwayMap
from breathvl.errors import InvalidAirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.model_card import load_card
from breathvl.perception.shipped import shipped_model_path
from breathvl.semantic.backend import register_backend
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal
from breathvl_wire.v1 import (
    common_pb2,
    perception_pb2,
    perception_pb2_grpc,
    registration_pb2,
    registration_pb2_grpc,
    semantic_pb2,
    semantic_pb2_grpc,
)
from services.common import wire
from services.common.grpc_server import channel, start_server
from services.common.maps import MapStore
from services.common.patients import UnknownPatient
from services.gateway.camera import SessionCamera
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


def _scope_frame(size: int = 400) -> np.ndarray:
    """A vignetted red wall with two dark lumens, black outside a centred disc."""
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    r = np.hypot(xx - size / 2, yy - size / 2)
    frame = np.zeros((size, size, 3), np.float32)
    frame[...] = (210, 120, 110)
    frame *= (1.0 - 0.5 * (r / (size * 0.7)) ** 2)[..., None]
    for cx, cy in ((0.35, 0.45), (0.62, 0.58)):
        frame[np.hypot(xx - cx * size, yy - cy * size) < size * 0.07] = (25, 15, 15)
    frame[r > size * 0.46] = 0
    return frame.astype(np.uint8)


def test_perception_with_optics_equals_the_librarys_stage() -> None:
    """A 400x400 scope with a field of view and a vignetting profile: the service,
    sent the 200x200 working frame with the optics of the 400x400 frame, answers what
    the stage :func:`local_tracker` builds answers (the real-scope lumens, the
    calibrated vignetting in the shading depth, the landmarks inside the field of
    view), bit for bit."""
    from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting
    from breathvl.perception.depth import make_depth_estimator
    from breathvl.perception.landmarks import OnnxLandmarkDetector
    from breathvl.perception.lumens import LumenDetector
    from breathvl.perception.stage import FovPerception, LocalPerception
    from breathvl.perception.working import WorkingPerception, working_intrinsics
    from services.gateway.stages import RemotePerception

    k = Intrinsics(fx=250.0, fy=250.0, cx=200.0, cy=200.0, width=400, height=400)
    optics = ScopeOptics(fov=FieldOfView("polygon", points=((20, 20), (300, 20), (300, 300),
                                                            (20, 300))),
                         vignetting=Vignetting(centre=(200.0, 200.0), radii=(0.0, 140.0, 283.0),
                                               gain=(1.0, 0.8, 0.45), frames=20))
    landmarks = OnnxLandmarkDetector(shipped_model_path("landmarks"))
    inner = LocalPerception(
        make_depth_estimator("shading", working_intrinsics(k, 2), vignetting=optics.vignetting,
                             vignetting_size=(400, 400)),
        landmarks, LumenDetector.for_scope(optics, (400, 400)))
    unfiltered = WorkingPerception(inner, k)
    library = FovPerception(unfiltered, optics.fov_mask(400, 400))
    frame = _scope_frame()
    expected = library.perceive(frame)
    servicer = PerceptionServicer(PerceptionSettings(depth_backend="shading",
                                                     landmark_model="shipped"))
    server, ch = _serve(lambda s: perception_pb2_grpc.add_PerceptionServicer_to_server(servicer, s),
                        "breathvl.v1.Perception")
    try:
        remote = RemotePerception(ch, SessionCamera.of(k, optics), timeout=30)
        got = remote.perceive(frame)
        assert got.depth.tobytes() == expected.depth.tobytes()
        assert got.lumens == expected.lumens and got.lumens
        assert got.landmarks == expected.landmarks and got.landmarks
        # the frame's right and bottom edges are outside the field of view
        assert len(got.landmarks) < len(unfiltered.perceive(frame).landmarks)
        assert all(20 <= d.x <= 300 and 20 <= d.y <= 300 for d in got.landmarks)
        stub = perception_pb2_grpc.PerceptionStub(ch)
        bad = perception_pb2.PerceiveRequest(
            image=wire.encode_image(frame[::2, ::2]), camera=remote.camera.working_message,
            optics=common_pb2.ScopeOptics(fov=common_pb2.FieldOfView(kind="circle")),
            optics_width=400, optics_height=400)
        for fix, words in ((lambda r: None, "optics.fov.circle"),
                           (lambda r: setattr(r, "optics_width", 300), "optics_width")):
            fix(bad)
            with pytest.raises(grpc.RpcError) as err:
                stub.Perceive(bad, timeout=10)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert words in (err.value.details() or "")
    finally:
        server.stop()  # type: ignore[attr-defined]
        ch.close()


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


@contextmanager
def _registration(store: MapStore) -> Iterator[grpc.Channel]:
    """A registration server on a free loopback port, and a channel to it."""
    servicer = RegistrationServicer(RegistrationSettings(), store)
    server, ch = _serve(
        lambda s: registration_pb2_grpc.add_RegistrationServicer_to_server(servicer, s),
        "breathvl.v1.Registration")
    try:
        yield ch
    finally:
        server.stop()  # type: ignore[attr-defined]
        ch.close()


def _tube_depth() -> np.ndarray:
    """(64, 64) float32 relative depth of a tube seen along its axis: far in the centre."""
    yy, xx = np.mgrid[0:64, 0:64] + 0.5
    r2 = ((xx - 32.0) ** 2 + (yy - 32.0) ** 2) / 32.0**2
    return (5.0 + 25.0 * np.exp(-3.0 * r2)).astype(np.float32)


def _hypotheses() -> list[Pose]:
    """Six poses in the Y airway (trachea along -z, RMB towards +x, LMB towards -x;
    the fourth 3 mm outside the trachea's wall), as the wire carries them
    (quaternions), so that both sides start from the same rotations."""
    down = np.array([0.0, 0.0, -1.0])
    rmb = np.array([0.6, 0.0, -0.8])
    poses = [Pose.look_at(np.array([0.0, 0.0, z]), down, np.array([0.0, -1.0, 0.0]))
             for z in (30.0, 20.0, 10.0)]
    poses += [Pose.look_at(np.array([8.0, 0.5, 25.0]), down, np.array([1.0, 0.0, 0.0])),
              Pose.look_at(np.array([6.0, 0.0, -8.0]), rmb, np.array([0.0, -1.0, 0.0])),
              Pose.look_at(np.array([-6.0, 0.0, -8.0]), rmb * [-1, 1, 1], np.array([0.0, 1.0, 0.0]))]
    return [wire.pose_from_proto(wire.pose_to_proto(p)) for p in poses]


def test_remote_hypotheses_equal_the_local_registrars(store: MapStore,
                                                      small_map: AirwayMap) -> None:
    from breathvl.perception.base import DepthResponse, LandmarkDetection
    from breathvl.registration.cost import CostWeights
    from breathvl.registration.stage import LocalRegistrar
    from services.gateway.stages import RemoteRegistrar

    store.put("P5", small_map, "blob")
    amap, _ = store.get("P5")  # the map the service loads
    weights = CostWeights(depth=0.5, landmarks=0.1, centerline=1.0, barrier=2.0)
    depth, response = _tube_depth(), DepthResponse(1.0, 0.0, 0.0)
    landmarks = [LandmarkDetection("RMB", 40.0, 30.0, 0.9, "lumen")]
    poses = _hypotheses()
    prior = np.array([0.0, 0.1, 0.2, 0.0, 0.5, 1.0])
    local = LocalRegistrar(amap, K, weights).register_hypotheses(
        depth, response, landmarks, poses, prior, refine=3, max_evaluations=30)
    with _registration(store) as ch:
        remote_registrar = RemoteRegistrar(ch, common_pb2.MapRef(patient_id="P5"),
                                           SessionCamera.of(K), weights, timeout=30)
        remote = remote_registrar.register_hypotheses(depth, response, landmarks, poses, prior,
                                                      refine=3, max_evaluations=30)
        no_prior = remote_registrar.register_hypotheses(depth, response, landmarks, poses,
                                                        None, refine=0, max_evaluations=30)
    np.testing.assert_allclose(remote.costs, local.costs, rtol=1e-12, atol=0)
    assert remote.refined_index == local.refined_index and len(remote.refined) == 3
    for r, l_ in zip(remote.refined, local.refined, strict=True):
        np.testing.assert_allclose(r.pose.matrix, l_.pose.matrix, atol=1e-9)
        assert (r.cost, r.initial_cost, r.evaluations) == pytest.approx(
            (l_.cost, l_.initial_cost, l_.evaluations), rel=1e-12)
        assert r.landmarks == l_.landmarks
    # the refined ones are the lowest cost + prior, and refining never costs more
    order = np.argsort(local.costs + prior, kind="stable")[:3]
    assert list(remote.refined_index) == [int(i) for i in order]
    assert all(r.cost <= r.initial_cost for r in remote.refined)
    np.testing.assert_allclose(no_prior.costs, local.costs, rtol=1e-12, atol=0)
    assert no_prior.refined_index == () and no_prior.refined == ()
    # an infinite prior (a branch the belief rules out) is not refused: refined last
    # (here not at all: 5 of 6)
    with _registration(store) as ch:
        ruled_out = RemoteRegistrar(ch, common_pb2.MapRef(patient_id="P5"),
                                    SessionCamera.of(K), weights, timeout=30
                                    ).register_hypotheses(depth, response, landmarks, poses,
                                                          np.array([np.inf] + [0.0] * 5),
                                                          refine=5, max_evaluations=5)
    assert len(ruled_out.refined_index) == 5 and 0 not in ruled_out.refined_index


def test_remote_hypotheses_with_a_refine_prior_equal_the_local_registrars(
        store: MapStore, small_map: AirwayMap) -> None:
    """The refinement's prior crosses to the service: the same refined poses, bit for
    bit, as the local registrar's with it, and other ones than without it."""
    from breathvl.perception.base import DepthResponse
    from breathvl.registration.cost import CostWeights
    from breathvl.registration.refine_prior import RefinePrior
    from breathvl.registration.stage import LocalRegistrar
    from services.gateway.stages import RemoteRegistrar

    store.put("P7", small_map, "blob")
    amap, _ = store.get("P7")
    weights = CostWeights(depth=0.5, landmarks=0.0, centerline=0.05, barrier=2.0)
    depth, response = _tube_depth(), DepthResponse(1.0, 0.0, 0.0)
    poses = _hypotheses()
    prior = RefinePrior.of([(poses[0].rotation, 0.5)], poses[0].position + 2.0, 0.01)
    local = LocalRegistrar(amap, K, weights)
    expected = local.register_hypotheses(depth, response, [], poses, None, refine=2,
                                         max_evaluations=30, refine_prior=prior)
    free = local.register_hypotheses(depth, response, [], poses, None, refine=2,
                                     max_evaluations=30)
    with _registration(store) as ch:
        remote = RemoteRegistrar(ch, common_pb2.MapRef(patient_id="P7"),
                                 SessionCamera.of(K), weights, timeout=30)
        got = remote.register_hypotheses(depth, response, [], poses, None, refine=2,
                                         max_evaluations=30, refine_prior=prior)
    assert got.refined_index == expected.refined_index
    for g, e in zip(got.refined, expected.refined, strict=True):
        assert np.array_equal(g.pose.matrix, e.pose.matrix) and g.cost == e.cost
    assert any(not np.array_equal(e.pose.matrix, f.pose.matrix)
               for e, f in zip(expected.refined, free.refined, strict=True))


def test_the_depth_sampling_crosses_to_the_service(store: MapStore, small_map: AirwayMap
                                                   ) -> None:
    """The navigator's ``center`` sampling gives the same hypotheses through the service
    as in process: the gateway sends the grid sampled so, and a caller that sends the
    full map names the sampling (``depth_sampling``) and gets the same costs."""
    from dataclasses import replace

    from breathvl.perception.base import DepthResponse
    from breathvl.registration.cost import CostWeights
    from breathvl.registration.options import DEFAULT_REGISTRATION
    from breathvl.registration.stage import LocalRegistrar
    from services.gateway.stages import RemoteRegistrar

    store.put("P8", small_map, "blob")
    amap, _ = store.get("P8")
    weights = CostWeights(depth=0.5, landmarks=0.0, centerline=0.05, barrier=2.0)
    depth, response = _tube_depth(), DepthResponse(1.0, 0.0, 0.0)
    poses = _hypotheses()
    by_options = {s: replace(DEFAULT_REGISTRATION, render_width=16, depth_sampling=s)
                  for s in ("area", "center")}
    local = {s: LocalRegistrar(amap, K, weights, o).register_hypotheses(
        depth, response, [], poses, None, refine=2, max_evaluations=30)
        for s, o in by_options.items()}
    assert local["area"].costs.tobytes() != local["center"].costs.tobytes()
    with _registration(store) as ch:
        remote = RemoteRegistrar(ch, common_pb2.MapRef(patient_id="P8"), SessionCamera.of(K),
                                 weights, timeout=30, options=by_options["center"])
        got = remote.register_hypotheses(depth, response, [], poses, None, refine=2,
                                         max_evaluations=30)
        stub = registration_pb2_grpc.RegistrationStub(ch)
        raw = {s: stub.RegisterHypotheses(registration_pb2.RegisterHypothesesRequest(
            map=common_pb2.MapRef(patient_id="P8"), camera=wire.intrinsics_to_proto(K),
            depth=wire.depth_to_proto(depth), depth_response=wire.response_to_proto(response),
            poses=wire.poses_to_proto(poses), weights=wire.weights_to_proto(weights),
            render_width=16, depth_sampling=sent), timeout=30)
            for s, sent in (("area", ""), ("center", "center"))}
    assert got.costs.tobytes() == local["center"].costs.tobytes()
    for g, e in zip(got.refined, local["center"].refined, strict=True):
        assert np.array_equal(g.pose.matrix, e.pose.matrix) and g.cost == e.cost
    for s in ("area", "center"):
        assert np.asarray(raw[s].costs).tobytes() == local[s].costs.tobytes()


def test_remote_registration_inside_a_field_of_view_equals_the_local_registrars(
        store: MapStore, small_map: AirwayMap) -> None:
    """The gateway's registrar with a field of view (the grid sent with NaN outside
    it) registers as ``LocalRegistrar(fov=...)`` does, one frame and many hypotheses."""
    from breathvl.perception.base import DepthResponse
    from breathvl.registration.cost import CostWeights
    from breathvl.registration.stage import LocalRegistrar
    from services.gateway.stages import RemoteRegistrar

    store.put("P6", small_map, "blob")
    amap, _ = store.get("P6")
    yy, xx = np.mgrid[0:64, 0:64] + 0.5
    fov = np.hypot(xx - 32.0, yy - 32.0) <= 24.0
    weights = CostWeights()
    depth, response = _tube_depth(), DepthResponse(1.0, 0.0, 0.0)
    depth[~fov] = 60.0  # black corners: no depth there
    poses = _hypotheses()
    local = LocalRegistrar(amap, K, weights, fov=fov)
    expected = local.register(depth, response, [], poses[1], reorient=True)
    expected_h = local.register_hypotheses(depth, response, [], poses, None, refine=2,
                                           max_evaluations=20)
    with _registration(store) as ch:
        remote = RemoteRegistrar(ch, common_pb2.MapRef(patient_id="P6"),
                                 replace(SessionCamera.of(K), fov=fov), weights, timeout=30)
        got = remote.register(depth, response, [], poses[1], reorient=True)
        got_h = remote.register_hypotheses(depth, response, [], poses, None, refine=2,
                                           max_evaluations=20)
    np.testing.assert_allclose(got.pose.matrix, expected.pose.matrix, atol=1e-9)
    assert (got.cost, got.evaluations) == pytest.approx((expected.cost, expected.evaluations),
                                                        rel=1e-12)
    np.testing.assert_allclose(got_h.costs, expected_h.costs, rtol=1e-12, atol=0)
    assert got_h.refined_index == expected_h.refined_index
    whole = LocalRegistrar(amap, K, weights).register_hypotheses(depth, response, [], poses,
                                                                 None, 0, 20)
    assert np.abs(whole.costs - expected_h.costs).max() > 1e-3  # the corners counted there
    with pytest.raises(ValueError, match="fewer than 4 cells"):
        RemoteRegistrar(channel("127.0.0.1:1"), common_pb2.MapRef(patient_id="P6"),
                        replace(SessionCamera.of(K), fov=np.zeros((64, 64), bool)), weights,
                        timeout=1)


def test_register_hypotheses_refusals_and_an_unreachable_service(
        store: MapStore, small_map: AirwayMap) -> None:
    from breathvl.errors import StageUnavailable
    from breathvl.perception.base import DepthResponse
    from breathvl.registration.cost import CostWeights
    from services.gateway.stages import RemoteRegistrar

    store.put("P6", small_map, "blob")
    poses = [wire.pose_to_proto(p) for p in _hypotheses()]
    req = registration_pb2.RegisterHypothesesRequest(
        map=common_pb2.MapRef(patient_id="nobody"), camera=wire.intrinsics_to_proto(K),
        depth=wire.depth_to_proto(_tube_depth()), poses=poses, refine=1)
    with _registration(store) as ch:
        stub = registration_pb2_grpc.RegistrationStub(ch)
        with pytest.raises(grpc.RpcError) as err:
            stub.RegisterHypotheses(req, timeout=10)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        req.map.patient_id = "P6"
        for change, words in (
                (lambda r: r.depth.CopyFrom(wire.depth_to_proto(np.ones((10, 10), np.float32))),
                 "10x10"),
                (lambda r: r.prior_cost.extend([0.0, 1.0]), "prior_cost has 2 values for 6 poses"),
                (lambda r: r.prior_cost.extend([math.nan] * 6), "got NaN"),
                (lambda r: r.ClearField("poses"), "between 1 and 4096 hypotheses, got 0"),
                (lambda r: setattr(r, "max_evaluations", 5000), "at most 1000"),
                (lambda r: r.refine_prior.rotations.add(rotation=[1.0] * 8, weight=1.0),
                 "a rotation prior needs 9 values, got 8"),
                (lambda r: setattr(r.refine_prior, "position_weight", 1.0),
                 "a position weight needs a position"),
                (lambda r: setattr(r, "depth_sampling", "nearest"),
                 "unknown depth sampling 'nearest'; known: area, center")):
            bad = registration_pb2.RegisterHypothesesRequest()
            bad.CopyFrom(req)
            change(bad)
            with pytest.raises(grpc.RpcError) as err:
                stub.RegisterHypotheses(bad, timeout=10)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert words in (err.value.details() or ""), err.value.details()
        # through the gateway's registrar a refusal holds the frame, as for Register
        remote = RemoteRegistrar(ch, common_pb2.MapRef(patient_id="P6"),
                                 SessionCamera.of(K), CostWeights(), timeout=10)
        with pytest.raises(StageUnavailable) as unavailable:
            remote.register_hypotheses(_tube_depth(), DepthResponse(1.0, 0.0, 0.0), [],
                                       _hypotheses(), np.zeros(2), refine=1, max_evaluations=10)
        assert unavailable.value.stage == "registration"
    with channel("127.0.0.1:1") as dead:  # nothing listens: the wait runs out
        remote = RemoteRegistrar(dead, common_pb2.MapRef(patient_id="P6"),
                                 SessionCamera.of(K), CostWeights(), timeout=0.3)
        with pytest.raises(StageUnavailable, match="registration unavailable: DEADLINE_EXCEEDED"):
            remote.register_hypotheses(_tube_depth(), DepthResponse(1.0, 0.0, 0.0), [],
                                       _hypotheses(), None, refine=1, max_evaluations=10)


class _Constant:
    """A test backend that always proposes the same branch."""

    name = "constant"

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, branch: str = "RMB") -> None:
        self.branch = branch

    def propose(self, frame: np.ndarray, frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        return SemanticProposal(self.branch, 0.5, (), f"context {context}", 0.9, frame_index,
                                0.1, self.name,
                                branch_posterior={self.branch: 0.9, "Trachea": 0.1})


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
                # the backend's whole posterior is forwarded, marked as present
                assert res.has_branch_posterior
                assert dict(res.branch_posterior) == {"RMB": 0.9, "Trachea": 0.1}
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
