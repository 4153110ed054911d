"""Library <-> wire conversions (``services.common.wire``, the services' boundary on
``breathvl_wire``), each tested both ways, and the checks on what comes off the wire."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics, Pose
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.registration.cost import CostWeights
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.start import StartHint
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common import wire
from tests.protos import camera_proto


def test_pose_goes_as_position_and_scalar_first_quaternion() -> None:
    # 90 degrees about CT z: camera x axis -> CT y axis
    rot = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    msg = wire.pose_to_proto(Pose(rot, np.array([1.0, 2.0, 3.0])))
    assert (msg.position.x, msg.position.y, msg.position.z) == (1.0, 2.0, 3.0)
    s = np.sqrt(0.5)
    np.testing.assert_allclose([msg.orientation.w, msg.orientation.x, msg.orientation.y,
                                msg.orientation.z], [s, 0.0, 0.0, s], atol=1e-12)
    back = wire.pose_from_proto(msg)
    np.testing.assert_allclose(back.rotation, rot, atol=1e-12)


def test_pose_from_proto_normalizes_and_refuses_a_zero_quaternion() -> None:
    msg = common_pb2.Pose(orientation=common_pb2.Quaternion(w=2.0))
    np.testing.assert_allclose(wire.pose_from_proto(msg).rotation, np.eye(3))
    with pytest.raises(ValueError, match="quaternion"):
        wire.pose_from_proto(common_pb2.Pose())


def test_intrinsics_round_trip_and_bad_distortion() -> None:
    k = Intrinsics(fx=120.0, fy=121.0, cx=99.5, cy=100.5, width=200, height=180,
                   distortion=(-0.2, 0.05, 0.001, 0.0, 0.0))
    assert wire.intrinsics_from_proto(wire.intrinsics_to_proto(k)) == k
    msg = wire.intrinsics_to_proto(k)
    del msg.distortion[:]
    assert wire.intrinsics_from_proto(msg).distortion == (0.0,) * 5
    msg.distortion.extend([0.1, 0.2])
    with pytest.raises(ValueError, match="5 coefficients"):
        wire.intrinsics_from_proto(msg)


@pytest.mark.parametrize("fmt", ["raw", "png"])
def test_lossless_images_round_trip_exactly(fmt: str) -> None:
    frame = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    np.testing.assert_array_equal(wire.decode_image(wire.encode_image(frame, fmt)), frame)


def test_jpeg_keeps_rgb_order() -> None:
    frame = np.zeros((32, 32, 3), np.uint8)
    frame[..., 0] = 200  # red
    out = wire.decode_image(wire.encode_image(frame, "jpeg"))
    assert out[..., 0].mean() > 180 and out[..., 2].mean() < 20


@pytest.mark.parametrize("image, words", [
    (common_pb2.Image(), "no image data"),
    (common_pb2.Image(encoded=b""), "empty"),
    (common_pb2.Image(encoded=b"\x89PNG garbage"), "decodable"),
    (common_pb2.Image(raw=common_pb2.RawImage(height=2, width=2, rgb=b"abc")), "RGB bytes"),
    (common_pb2.Image(raw=common_pb2.RawImage(height=0, width=2)), "invalid size"),
])
def test_bad_images_say_why(image: common_pb2.Image, words: str) -> None:
    with pytest.raises(BadFrame, match=words):
        wire.decode_image(image)


def test_depth_response_landmarks_lumens_proposals_round_trip() -> None:
    depth = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    np.testing.assert_array_equal(wire.depth_from_proto(wire.depth_to_proto(depth)), depth)
    with pytest.raises(ValueError, match="bytes"):
        wire.depth_from_proto(common_pb2.DepthMap(height=3, width=4, float32=b"1234"))
    r = DepthResponse(0.8, -0.32, 0.0)
    assert wire.response_from_proto(wire.response_to_proto(r)) == r
    d = LandmarkDetection("RB1", 10.5, 20.25, 0.75, "lumen")
    assert wire.landmark_from_proto(wire.landmark_to_proto(d)) == d
    lumens = [Lumen(0, 1.0, 2.0, 30.0, 0, None, 0.5, 0), Lumen(1, 3.0, 4.0, 10.0, 1, 0, 0.7, 0)]
    assert [wire.lumen_from_proto(wire.lumen_to_proto(lm)) for lm in lumens] == lumens
    p = SemanticProposal("RMB", 0.4, (ProposedLandmark("RUL", 5.0, 6.0),), "carina ahead", 0.8,
                         12, 7.5, "atlas")
    assert wire.proposal_from_proto(wire.proposal_to_proto(p)) == p
    rej = SemanticProposal.rejection("dark frame", frame=3, latency_ms=1.0, backend="atlas")
    assert wire.proposal_from_proto(wire.proposal_to_proto(rej)) == rej


def test_pose_keeps_the_quaternion_sign_scipy_gives() -> None:
    # 270 degrees about z: scipy's quaternion has w < 0; the wire sends it as is
    rot = Rotation.from_euler("z", 270, degrees=True).as_matrix()
    pose = Pose(rot, np.zeros(3))
    msg = wire.pose_to_proto(pose)
    q = [msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z]
    assert q == list(pose.quaternion_wxyz_as_computed)
    np.testing.assert_allclose(np.abs(q), np.abs(pose.quaternion_wxyz), atol=1e-15)
    np.testing.assert_allclose(wire.pose_from_proto(msg).rotation, rot, atol=1e-12)


@pytest.mark.parametrize("position, w", [((float("nan"), 0.0, 0.0), 1.0),
                                         ((0.0, 0.0, 0.0), float("inf"))])
def test_pose_from_proto_refuses_non_finite_values(position: tuple[float, float, float],
                                                    w: float) -> None:
    x, y, z = position
    msg = common_pb2.Pose(position=common_pb2.Vec3(x=x, y=y, z=z),
                          orientation=common_pb2.Quaternion(w=w))
    with pytest.raises(ValueError, match="finite"):
        wire.pose_from_proto(msg)


def test_encode_image_refuses_a_frame_that_is_not_rgb_and_an_unknown_format() -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        wire.encode_image(np.zeros((4, 4), np.uint8), "png")
    with pytest.raises(ValueError, match="unknown image format 'gif'"):
        wire.encode_image(np.zeros((4, 4, 3), np.uint8), "gif")


def test_weights_and_motion_context_round_trip() -> None:
    w = CostWeights(depth=1.0, landmarks=0.5, centerline=0.25)
    assert wire.weights_from_proto(wire.weights_to_proto(w)) == w
    barrier = CostWeights(depth=0.5, landmarks=0.0, centerline=0.05, barrier=2.0)
    assert wire.weights_from_proto(wire.weights_to_proto(barrier)) == barrier
    c = MotionContext(("Trachea", "RMB"))
    assert wire.context_from_proto(wire.context_to_proto(c)) == c


def test_proposal_to_dict_is_the_librarys_to_dict() -> None:
    p = SemanticProposal(branch="RMB", insertion_depth=0.25,
                         landmarks=(ProposedLandmark("RUL", 10.5, 4.0),),
                         description="carina ahead", confidence=0.8, frame=4,
                         latency_ms=12.5, backend="atlas", rejected=None)
    assert wire.proposal_to_dict(wire.proposal_to_proto(p)) == p.to_dict()
    rejected = SemanticProposal(branch=None, insertion_depth=0.0, landmarks=(), description="",
                                confidence=0.0, frame=1, latency_ms=0.0, backend="atlas",
                                rejected="timeout")
    assert wire.proposal_to_dict(wire.proposal_to_proto(rejected)) == rejected.to_dict()


def test_finite_or_none() -> None:
    assert wire.finite_or_none(1.5) == 1.5
    assert wire.finite_or_none(float("nan")) is None
    assert wire.finite_or_none(float("-inf")) is None


# -- what the Track fuzz found (issue 18): checks on what comes off the wire -------------
@pytest.mark.parametrize("fields, words", [
    ({"fx": float("nan")}, "fx=nan"),
    ({"cy": float("inf")}, "cy=inf"),
    ({"fx": 0.9, "fy": 0.9, "cx": 0.5, "cy": 0.5}, "fx=0.9 px is outside \\[10, 10000\\] px"),
    ({"fy": 1e300}, "fy=1e\\+300"),
    ({"cx": -1e6}, "cx=-1e\\+06 px is outside the 200x200 image"),
    ({"cy": 201.0}, "cy=201 px is outside"),
    ({"width": 1, "height": 1}, "1x1 is too small"),
    ({"width": 4097, "height": 4096}, "too large"),
    ({"distortion": [1e30, 0.0, 0.0, 0.0, 0.0]}, "distortion coefficients must be within"),
    ({"distortion": [0.0, 0.0, float("nan"), 0.0, 0.0]}, "finite"),
])
def test_intrinsics_from_proto_refuses_absurd_cameras_naming_the_field(
        fields: dict[str, object], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        wire.intrinsics_from_proto(camera_proto(**fields))


def test_intrinsics_from_proto_keeps_cameras_at_the_edges_of_the_checks() -> None:
    # principal point on the border, fields of view of about 1 and 170 degrees, 8 px
    for fields in ({"cx": 0.0, "cy": 200.0}, {"fx": 10.0, "fy": 10000.0},
                   {"width": 8, "height": 8, "cx": 4.0, "cy": 4.0, "fx": 6.0, "fy": 6.0},
                   {"distortion": [-100.0, 100.0, 0.0, 0.0, 100.0]}):
        wire.intrinsics_from_proto(camera_proto(**fields))


def _png_header(width: int, height: int) -> bytes:
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr
            + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)))


@pytest.mark.parametrize("fmt, params", [("jpeg", []), ("png", [])])
def test_encoded_size_reads_the_header(fmt: str, params: list[int]) -> None:
    frame = np.zeros((30, 40, 3), np.uint8)
    assert wire.encoded_size(wire.encode_image(frame, fmt).encoded) == (40, 30)
    import cv2

    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert wire.encoded_size(buf.tobytes()) == (40, 30)
    assert wire.encoded_size(_png_header(100_000, 7)) == (100_000, 7)


def test_a_huge_png_header_is_refused_before_anything_is_decoded(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A 30000x30000 px PNG of a few hundred bytes (a decompression bomb: OpenCV
    allocated 2.7 GB for it) and a 100000x100000 one (OpenCV raised cv2.error, not
    BadFrame, which ended the stream)."""
    import cv2

    def never(*args: object) -> None:
        raise AssertionError("decoded")

    monkeypatch.setattr(cv2, "imdecode", never)
    for w, h in ((30_000, 30_000), (100_000, 100_000), (0, 10)):
        with pytest.raises(BadFrame, match=f"invalid size {w}x{h}"):
            wire.decode_image(common_pb2.Image(encoded=_png_header(w, h)))
    png = wire.encode_image(np.zeros((48, 64, 3), np.uint8), "png")
    with pytest.raises(BadFrame, match="frame is 64x48 px but the camera is 200x200 px"):
        wire.decode_image(png, 200, 200)
    with pytest.raises(BadFrame, match="frame is 64x48 px but the camera is 200x200 px"):
        wire.decode_image(wire.encode_image(np.zeros((48, 64, 3), np.uint8)), 200, 200)


def test_decode_image_says_bad_frame_for_an_opencv_error_and_other_formats(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import cv2

    ok, bmp = cv2.imencode(".bmp", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(BadFrame, match="neither a JPEG nor a PNG"):
        wire.decode_image(common_pb2.Image(encoded=bmp.tobytes()))
    png = wire.encode_image(np.zeros((8, 8, 3), np.uint8), "png")

    def fails(*args: object) -> None:
        raise cv2.error("validateInputImageSize")

    monkeypatch.setattr(cv2, "imdecode", fails)
    with pytest.raises(BadFrame, match="decodable"):
        wire.decode_image(png)


def test_frame_from_proto_refuses_an_index_beyond_int64_and_non_finite_timestamps() -> None:
    image = wire.encode_image(np.zeros((4, 6, 3), np.uint8))
    frame, index, timestamp = wire.frame_from_proto(
        tracking_pb2.Frame(image=image, index=2**63 - 1, timestamp=-1.5), 6, 4)
    assert (frame.shape, index, timestamp) == ((4, 6, 3), 2**63 - 1, -1.5)
    for index in (2**63, 2**64 - 1):
        with pytest.raises(BadFrame, match="too large"):
            wire.frame_from_proto(tracking_pb2.Frame(image=image, index=index))
    for t in (float("nan"), float("inf"), float("-inf")):
        with pytest.raises(BadFrame, match="timestamp must be a finite number"):
            wire.frame_from_proto(tracking_pb2.Frame(image=image, index=1, timestamp=t))


# -- issue 14: the branch posterior, the tracking quality and the session's start --------
def test_branch_posterior_round_trips_and_none_differs_from_empty() -> None:
    posterior = {"RMB": 0.75, "Trachea": 0.2, "LMB": 0.05}
    p = SemanticProposal("RMB", 0.4, (), "", 0.75, 3, 1.0, "atlas", branch_posterior=posterior)
    msg = wire.proposal_to_proto(p)
    assert msg.has_branch_posterior and dict(msg.branch_posterior) == posterior
    assert wire.proposal_from_proto(msg) == p
    assert wire.proposal_to_dict(msg)["branch_posterior"] == posterior
    given: dict[str, float] | None
    for given in (None, {}):
        q = SemanticProposal("RMB", 0.4, (), "", 0.75, 3, 1.0, "openai", branch_posterior=given)
        msg = wire.proposal_to_proto(q)
        assert msg.has_branch_posterior is (given is not None)
        assert wire.proposal_from_proto(msg).branch_posterior == given
    # a posterior sent without the flag is not one (the flag says whether there is one)
    msg = common_pb2.SemanticProposal(branch="RMB", frame=1, branch_posterior={"RMB": 1.0})
    assert wire.proposal_from_proto(msg).branch_posterior is None


def test_tracking_quality_fields_round_trip_and_none_leaves_them_absent() -> None:
    q = TrackingQuality(TrackingState.UNCERTAIN, 0.625, 7.5)
    msg = tracking_pb2.PoseUpdate(frame=4, **wire.quality_fields(q))
    assert (msg.tracking_state, msg.confidence, msg.position_spread_mm) == (
        "uncertain", 0.625, 7.5)
    assert wire.quality_from_proto(msg) == q
    # a lost track at confidence 0 and spread 0: present, not "absent" (proto3 optional)
    lost = TrackingQuality(TrackingState.LOST, 0.0, 0.0)
    assert wire.quality_from_proto(tracking_pb2.PoseUpdate(**wire.quality_fields(lost))) == lost
    none = tracking_pb2.PoseUpdate(frame=4, **wire.quality_fields(None))
    assert none.tracking_state == ""
    assert not none.HasField("confidence") and not none.HasField("position_spread_mm")
    assert wire.quality_from_proto(none) is None


@pytest.mark.parametrize("fields, words", [
    ({"tracking_state": "found", "confidence": 0.5, "position_spread_mm": 1.0},
     "tracking_state must be one of tracking, uncertain, lost, got 'found'"),
    ({"tracking_state": "tracking", "confidence": 0.5},
     "'tracking' without position_spread_mm"),
    ({"tracking_state": "lost"}, "without confidence and position_spread_mm"),
    ({"tracking_state": "lost", "confidence": float("nan"), "position_spread_mm": 1.0},
     "finite"),
])
def test_quality_from_proto_refuses_what_no_tracker_sends(fields: dict[str, object],
                                                          words: str) -> None:
    with pytest.raises(ValueError, match=words):
        wire.quality_from_proto(tracking_pb2.PoseUpdate(**fields))  # type: ignore[arg-type]


def test_start_round_trips_as_a_branch_or_a_pose() -> None:
    branch = StartHint(branch="RMB", insertion_depth=0.25)
    msg = wire.start_to_proto(branch)
    assert msg.WhichOneof("start") == "branch"
    assert (msg.branch.branch, msg.branch.insertion_depth) == ("RMB", 0.25)
    assert wire.start_from_proto(msg) == branch
    rot = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    pose = StartHint(pose=Pose(rot, np.array([1.0, -2.0, 30.0])))
    back = wire.start_from_proto(wire.start_to_proto(pose))
    assert back.branch is None and back.pose is not None
    np.testing.assert_allclose(back.pose.rotation, rot, atol=1e-12)
    np.testing.assert_allclose(back.pose.position, [1.0, -2.0, 30.0])


@pytest.mark.parametrize("kwargs, words", [
    ({}, "start: set branch"),
    ({"branch": {"branch": "", "insertion_depth": 0.5}}, "start.branch: the branch name is empty"),
    ({"branch": {"branch": "RMB", "insertion_depth": 1.5}},
     r"start.branch: insertion_depth must be in \[0, 1\], got 1.5"),
    ({"branch": {"branch": "RMB", "insertion_depth": float("nan")}}, "got nan"),
    ({"pose": {}}, "start.pose: pose needs a finite position and a non-zero quaternion"),
])
def test_start_from_proto_names_the_bad_field(kwargs: dict[str, object], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        wire.start_from_proto(tracking_pb2.TrackStart(**kwargs))  # type: ignore[arg-type]


def _hd_frame() -> np.ndarray:
    """A 1280x720 frame with structure at every scale (gradients and a dark disc)."""
    y, x = np.mgrid[0:720, 0:1280]
    r = np.hypot(x - 640, y - 360)
    base = np.clip(220 - 180 * np.exp(-(r / 120) ** 2), 0, 255)
    return np.stack([base, base * 0.7 + x % 37, base * 0.6 + y % 23], axis=2).astype(np.uint8)


def test_a_jpeg_decoded_reduced_is_close_to_the_full_decoding_reduced() -> None:
    from breathvl.perception.working import reduce_frame

    img = wire.encode_image(_hd_frame(), "jpeg")
    small = wire.decode_image_reduced(img, 1280, 720, 4)
    assert small.shape == (180, 320, 3) and small.dtype == np.uint8
    ref = reduce_frame(wire.decode_image(img, 1280, 720), 4)
    assert float(np.abs(small.astype(float) - ref.astype(float)).mean()) < 3.0
    assert np.array_equal(wire.decode_image_reduced(img, 1280, 720, 1),
                          wire.decode_image(img, 1280, 720))


def test_a_png_or_raw_frame_is_decoded_and_reduced_exactly() -> None:
    from breathvl.perception.working import reduce_frame

    frame = _hd_frame()
    for fmt in ("png", "raw"):
        small = wire.decode_image_reduced(wire.encode_image(frame, fmt), 1280, 720, 4)
        assert np.array_equal(small, reduce_frame(frame, 4)), fmt


def test_a_reduced_decoding_refuses_a_frame_of_another_size_or_corrupt_bytes() -> None:
    img = wire.encode_image(_hd_frame(), "jpeg")
    with pytest.raises(BadFrame, match="1280x720 px but the camera is 640x360"):
        wire.decode_image_reduced(img, 640, 360, 2)
    cut = common_pb2.Image(encoded=img.encoded[: len(img.encoded) // 3])
    with pytest.raises(BadFrame):
        wire.decode_image_reduced(cut, 1280, 720, 4)
    msg = tracking_pb2.Frame(index=3, timestamp=0.2, image=img)
    frame, index, t = wire.frame_from_proto(msg, 1280, 720, factor=4)
    assert frame.shape == (180, 320, 3) and (index, t) == (3, 0.2)
