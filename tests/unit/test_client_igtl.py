"""OpenIGTLink out (breathvl_client.igtl): a real OpenIGTLink server (sockets, every
message decoded by pyigtl) receives the TRANSFORMs ``Scope`` and ``ScopeCamera`` and
the STRING ``Branch`` per tracked frame from the client's Track loop (the fake
tracker of test_client_track), the transforms converted to RAS for an LPS map and
unchanged for a RAS map; ``ScopeCamera`` drives SlicerIGT's Viewpoint (its camera
derived as Viewpoint.py derives it) to look along the scope's view; a server that
closes mid-stream or is not there never stops tracking."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import grpc
import numpy as np
import pyigtl
import pytest

from breathvl.geometry import LPS_TO_RAS, points_to_ras, to_ras
from breathvl_client.errors import UsageError
from breathvl_client.grpc_track import TrackConfig, TrackStream
from breathvl_client.igtl import IgtlPoses, IgtlSender, parse_igtl_target, scope_camera
from tests.unit.test_client_track import TOKEN, EchoTracker, camera, echo_pose, frames


class IgtlReceiver:
    """An OpenIGTLink server on 127.0.0.1 that keeps every message it receives, in
    order; with ``close_after`` it closes its first connection after that many
    messages (and accepts the next). ``ended`` counts the connections it is done
    with (closed by it, or read to their end)."""

    def __init__(self, close_after: int | None = None) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.close_after = close_after
        self.messages: list[Any] = []
        self.connections = 0
        self.ended = 0
        self._stop = False
        threading.Thread(target=self._serve, daemon=True).start()

    def _read(self, conn: socket.socket, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = conn.recv(n - len(data))
            if not chunk:
                raise ConnectionError("closed")
            data += chunk
        return data

    def _serve(self) -> None:
        while not self._stop:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            first = self.connections == 1
            with conn:
                try:
                    while True:
                        if first and self.close_after is not None and \
                                len(self.messages) >= self.close_after:
                            break
                        header = pyigtl.MessageBase.parse_header(
                            self._read(conn, pyigtl.MessageBase.IGTL_HEADER_SIZE))
                        body = self._read(conn, header["body_size"])
                        msg = pyigtl.MessageBase.create_message(header["message_type"])
                        msg.unpack(header, body)
                        self.messages.append(msg)
                except (ConnectionError, OSError):
                    pass
            self.ended += 1

    def of(self, device: str) -> list[Any]:
        return [m for m in self.messages if m.device_name == device]

    def wait_for(self, count: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.messages) < count and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self) -> None:
        self._stop = True
        self.sock.close()


def viewpoint_camera(tool_camera_to_ras: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
    """(position, unit view direction, view-up) in RAS of the 3D view's camera that
    SlicerIGT's Viewpoint module ("bullseye" mode, 6 DoF, camera offsets 0: its
    defaults) sets from a transform node, as written in SlicerIGT's
    Viewpoint/Viewpoint.py (SlicerIGT/SlicerIGT at 47c8b3a5eb0e):

    - line 998, ``bullseyeUpdate``: the node's transform to world is the
      ``toolCameraToRASTransform``;
    - line 1108: the camera position is that transform applied to camera point
      ``[XPos, YPos, ZPos]`` = (0, 0, 0);
    - line 1119: the focal point is camera point ``[XPos, YPos, ZPos - 200]``, "lies in
      -z (which is the direction that the camera is facing)";
    - lines 1161-1163: the view-up is camera vector ``[0, 1, 0]`` ("standard up
      direction in OpenGL") through ``TransformVectorAtPoint``;
    - lines 1186-1188: ``camera.SetPosition``, ``SetFocalPoint``, ``SetViewUp`` of the
      vtkCamera (whose direction of projection is focal point minus position).
    """
    m = np.asarray(tool_camera_to_ras, dtype=np.float64)
    position = (m @ [0.0, 0.0, 0.0, 1.0])[:3]
    focal = (m @ [0.0, 0.0, -200.0, 1.0])[:3]
    up = m[:3, :3] @ [0.0, 1.0, 0.0]
    direction = focal - position
    return position, direction / np.linalg.norm(direction), up


def _track(target: str, n: int, sender: IgtlSender,
           video: Iterator[np.ndarray] | None = None) -> Any:
    cfg = TrackConfig(patient_id="P", camera=camera(), fps=10.0, image_format="raw", fast=True)
    with grpc.insecure_channel(target) as ch:
        out = TrackStream(ch, cfg, frames(n) if video is None else video,
                          [("authorization", f"Bearer {TOKEN}")],
                          listener=IgtlPoses(sender)).run()
    sender.close()
    return out


def test_to_ras_flips_x_and_y_of_an_lps_transform_and_keeps_ras() -> None:
    m = np.eye(4)
    m[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_array_equal(to_ras(m, "LPS")[:3, 3], [-1.0, -2.0, 3.0])
    np.testing.assert_array_equal(to_ras(m, "RAS"), m)
    np.testing.assert_array_equal(to_ras(to_ras(m, "LPS"), "LPS"), m)  # its own inverse
    np.testing.assert_array_equal(points_to_ras(np.array([[1.0, 2.0, 3.0]]), "LPS"),
                                  [[-1.0, -2.0, 3.0]])
    with pytest.raises(ValueError, match="orientation"):
        to_ras(m, None)


def test_igtl_targets_parse_with_slicers_default_port() -> None:
    assert parse_igtl_target("slicer.local") == ("slicer.local", 18944)
    assert parse_igtl_target("10.0.0.2:18945") == ("10.0.0.2", 18945)
    for bad in ("", ":18944", "host:port", "host:0", "host:70000"):
        with pytest.raises(UsageError, match="HOST:PORT"):
            parse_igtl_target(bad)


@pytest.mark.parametrize("orientation", ["LPS", "RAS"])
def test_one_transform_per_tracked_frame_in_ras(tracker_server: Any, orientation: str) -> None:
    n = 12
    receiver = IgtlReceiver()
    try:
        sender = IgtlSender("127.0.0.1", receiver.port, warn=lambda m: None)
        assert sender.wait_connected(5.0)
        out = _track(tracker_server(EchoTracker(orientation=orientation)), n, sender)
        receiver.wait_for(3 * n)
    finally:
        receiver.close()
    assert out.error is None and len(out.collector.poses) == n
    transforms = receiver.of("Scope")
    cameras = receiver.of("ScopeCamera")
    strings = receiver.of("Branch")
    assert [m.device_name for m in receiver.messages[:3]] == ["Scope", "ScopeCamera", "Branch"]
    assert [m.message_type for m in transforms + cameras] == ["TRANSFORM"] * (2 * n)
    assert len(strings) == n and sender.stats.sent == n and sender.stats.skipped == 0
    flip = LPS_TO_RAS if orientation == "LPS" else np.eye(4)
    for k, (t, c, s) in enumerate(zip(transforms, cameras, strings, strict=True)):
        expected = flip @ echo_pose(k).matrix
        np.testing.assert_allclose(t.matrix, expected, atol=1e-5)
        position, direction, up = viewpoint_camera(c.matrix)
        np.testing.assert_allclose(position, expected[:3, 3], atol=1e-4)
        np.testing.assert_allclose(direction, expected[:3, 2], atol=1e-5)  # Scope's +z
        np.testing.assert_allclose(up, -expected[:3, 1], atol=1e-5)  # Scope's -y
        fields = dict(kv.split("=", 1) for kv in s.string.split(";"))
        assert fields["frame"] == str(k)
        assert fields["branch"] == ("Trachea" if k < 3 else "RMB")
        assert float(fields["insertion_depth"]) == pytest.approx(0.1 * k, abs=1e-4)
    if orientation == "LPS":  # x and y flipped: the position (k, 2k, 3) becomes (-k, -2k, 3)
        np.testing.assert_allclose(transforms[5].matrix[:3, 3], [-5.0, -10.0, 3.0], atol=1e-5)


def test_viewpoint_on_scope_camera_looks_along_the_scopes_z_with_its_minus_y_up() -> None:
    """Viewpoint's camera (derived as SlicerIGT's Viewpoint.py does, see
    :func:`viewpoint_camera`) on ``ScopeCamera`` sits at the scope's position, looks
    along the Scope pose's +z (the OpenCV view direction) and has the Scope pose's -y
    (the image's up) as view-up; on ``Scope`` itself it would look backwards."""
    rng = np.random.default_rng(29)
    for _ in range(20):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        rot = q * np.sign(np.diag(r))
        if np.linalg.det(rot) < 0:
            rot[:, 0] = -rot[:, 0]
        scope = np.eye(4)
        scope[:3, :3], scope[:3, 3] = rot, rng.uniform(-150.0, 150.0, 3)
        camera = scope_camera(scope)
        np.testing.assert_allclose(camera[:3, :3] @ camera[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(camera[:3, :3]) == pytest.approx(1.0)  # a rotation, no mirror
        position, direction, up = viewpoint_camera(camera)
        np.testing.assert_allclose(position, scope[:3, 3], atol=1e-9)
        np.testing.assert_allclose(direction, rot[:, 2], atol=1e-9)
        np.testing.assert_allclose(up, -rot[:, 1], atol=1e-9)
        _, backwards, upside_down = viewpoint_camera(scope)
        np.testing.assert_allclose(backwards, -rot[:, 2], atol=1e-9)
        np.testing.assert_allclose(upside_down, rot[:, 1], atol=1e-9)


def test_a_server_that_closes_mid_stream_does_not_stop_tracking(tracker_server: Any) -> None:
    n = 40
    receiver = IgtlReceiver(close_after=15)  # 5 poses, then the connection closes
    warnings: list[str] = []
    try:
        sender = IgtlSender("127.0.0.1", receiver.port, warn=warnings.append)
        assert sender.wait_connected(5.0)

        def reconnected_before(at: int) -> Iterator[np.ndarray]:
            """The frames; frame ``at`` once the sender has connected again (on a
            loaded machine its backoff may outlast the stream's first frames)."""
            for i, f in enumerate(frames(n)):
                deadline = time.monotonic() + 60.0
                while i == at and sender.stats.connects < 2 and time.monotonic() < deadline:
                    time.sleep(0.01)
                yield f

        out = _track(tracker_server(EchoTracker(delay_s=0.02)), n, sender,
                     reconnected_before(n - 10))

        # the sender has closed: the receiver has read all once it is done with every
        # connection the sender made
        deadline = time.monotonic() + 60.0
        while receiver.ended < sender.stats.connects and time.monotonic() < deadline:
            time.sleep(0.01)
        assert receiver.ended == sender.stats.connects, (receiver.ended, sender.stats)
    finally:
        receiver.close()
    assert out.error is None and len(out.collector.poses) == n  # every frame tracked
    assert sender.stats.disconnects >= 1 and receiver.connections >= 2
    assert any("closed the connection" in w for w in warnings)
    frames_seen = [int(dict(kv.split("=", 1) for kv in m.string.split(";"))["frame"])
                   for m in receiver.of("Branch")]
    assert frames_seen == sorted(frames_seen)  # in frame order
    # delivery resumed after the reconnection (a pose due while the link was down is
    # skipped, never held back, so the last few may be missing on a loaded machine)
    assert frames_seen[-1] >= n - 5
    assert sender.stats.sent + sender.stats.skipped == n


def test_no_server_no_pose_waits(tracker_server: Any) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    warnings: list[str] = []
    sender = IgtlSender("127.0.0.1", port, warn=warnings.append)
    out = _track(tracker_server(EchoTracker()), 8, sender)
    assert out.error is None and len(out.collector.poses) == 8
    assert sender.stats.sent == 0 and sender.stats.skipped == 8
    assert len([w for w in warnings if "not reachable" in w]) == 1  # said once


def test_a_map_without_orientation_is_refused_with_igtl(tracker_server: Any) -> None:
    sender = IgtlSender("127.0.0.1", 9, warn=lambda m: None)
    with pytest.raises(UsageError, match="orientation"):
        _track(tracker_server(EchoTracker(orientation="")), 3, sender)
    sender.close()


def _newest(server: Any, device: str, is_last: Any, timeout: float = 10.0) -> Any:
    """The newest message of ``device`` that pyigtl's server has received once
    ``is_last`` holds for it, or the newest by ``timeout`` (its receiving thread can lag
    behind the sender on a busy machine, and each read takes the message away)."""
    deadline = time.monotonic() + timeout
    newest = None
    while time.monotonic() < deadline:
        m = server.wait_for_message(device, timeout=0.1)
        if m is not None:
            newest = m
            if is_last(m):
                break
    return newest


def test_pyigtls_own_server_receives_the_scope_and_branch(tracker_server: Any) -> None:
    """Interoperability with pyigtl's OpenIGTLinkServer (it keeps the newest message
    per device): after the stream, the newest Scope transform is the last pose in RAS."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    try:
        sender = IgtlSender("127.0.0.1", port, warn=lambda m: None)
        assert sender.wait_connected(5.0)
        out = _track(tracker_server(EchoTracker(orientation="LPS")), 6, sender)
        want = LPS_TO_RAS @ echo_pose(5).matrix
        scope = _newest(server, "Scope", lambda m: np.allclose(m.matrix, want, atol=1e-5))
        camera_msg = _newest(server, "ScopeCamera", lambda m: np.allclose(
            m.matrix, scope_camera(want), atol=1e-5))
        branch = _newest(server, "Branch", lambda m: m.string.endswith("frame=5"))
    finally:
        server.stop()
    assert out.error is None and scope is not None and branch is not None
    np.testing.assert_allclose(scope.matrix, LPS_TO_RAS @ echo_pose(5).matrix, atol=1e-5)
    assert camera_msg is not None
    np.testing.assert_allclose(camera_msg.matrix, scope_camera(scope.matrix), atol=1e-5)
    assert branch.string.startswith("branch=RMB;") and branch.string.endswith("frame=5")
