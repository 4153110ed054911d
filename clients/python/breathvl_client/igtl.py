"""Poses out over OpenIGTLink, to 3D Slicer (SlicerIGT's OpenIGTLinkIF) or any
OpenIGTLink server (``breathvl-client track --igtl HOST:PORT``).

Per tracked frame, in frame order, three messages (packed by ``pyigtl``, the
maintained Python OpenIGTLink library):

- ``TRANSFORM``, device name ``Scope``: the 4×4 camera-to-patient transform, mm, in
  **RAS** (Slicer's scene frame): a pose on an LPS map is flipped
  (:func:`to_ras`), a RAS map's is sent as it is. The camera frame
  is OpenCV's (x right, y down, z forward along the scope's view).
- ``TRANSFORM``, device name ``ScopeCamera``: the same pose in the camera convention
  of SlicerIGT's Viewpoint module (and of VTK/OpenGL cameras): x right, y up, looking
  along -z, i.e. ``Scope · diag(1, -1, -1, 1)`` (:func:`scope_camera`). Viewpoint
  driven by it looks where the scope looks, with the image's up as the view's up.
- ``STRING``, device name ``Branch``:
  ``branch=<name>;insertion_depth=<0..1>;tracking_state=<state>;frame=<index>``
  (``tracking_state`` is empty for methods that do not estimate it).

Tracking never waits for OpenIGTLink. :class:`IgtlSender` sends from its own
thread; while the server is not there (not started, gone, closed the connection)
the poses are not queued but counted as ``skipped``, and it reconnects with a
backoff (0.5 s doubling to 8 s), saying so once per outage. When it is back the
next pose goes out: a navigation display wants the newest pose, not a backlog.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyigtl
from numpy.typing import NDArray

from breathvl_client.errors import UsageError
from breathvl_wire.poses import pose_from_proto
from breathvl_wire.v1 import tracking_pb2

IGTL_PORT = 18944
"""3D Slicer's OpenIGTLinkIF listens here by default."""
TRANSFORM_DEVICE = "Scope"
CAMERA_DEVICE = "ScopeCamera"
STRING_DEVICE = "Branch"
OPENCV_TO_VIEWPOINT = np.diag([1.0, -1.0, -1.0, 1.0])
"""From a Viewpoint camera frame (x right, y up, looking along -z: SlicerIGT's
Viewpoint.py puts the focal point at camera (0, 0, -200) and the view-up at camera
(0, 1, 0)) to an OpenCV camera frame (x right, y down, looking along +z): a half turn
about x, its own inverse."""
MAX_QUEUED = 64
"""Messages waiting for the socket at most (a slow server: the oldest go first)."""
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
"""The 4×4 change of patient frame from LPS (DICOM, ITK) to RAS (3D Slicer's scene)
and back: x and y flip."""


def to_ras(matrix: NDArray[np.float64], orientation: str | None) -> NDArray[np.float64]:
    """A (4, 4) transform into the patient frame ``orientation`` ("RAS" or "LPS") as a
    transform into RAS: ``LPS_TO_RAS @ matrix`` for LPS, unchanged for RAS.
    ValueError for another or an unknown orientation (guessing would mirror it)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"a transform is 4x4, got {m.shape}")
    if orientation == "RAS":
        return m.copy()
    if orientation == "LPS":
        return np.asarray(LPS_TO_RAS @ m, dtype=np.float64)
    raise ValueError(f"the map's patient frame is {orientation!r}: RAS or LPS is needed to "
                     "convert to RAS (set 'orientation' in its centerline.json)")


def parse_igtl_target(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``HOST`` (port 18944) as (host, port); UsageError otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(IGTL_PORT)
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UsageError(f"--igtl must be HOST:PORT (3D Slicer's OpenIGTLinkIF: port "
                         f"{IGTL_PORT}), got {text!r}")
    return host, int(port)


def scope_camera(scope: NDArray[np.float64]) -> NDArray[np.float64]:
    """The ``ScopeCamera`` transform from the ``Scope`` one: (4, 4) float64, camera-to-RAS,
    mm, with the camera frame turned from OpenCV's to Viewpoint's (x kept, y and z
    negated): its -z is the scope's view direction, its +y the image's up (the
    scope's -y); position unchanged."""
    return np.asarray(scope, dtype=np.float64) @ OPENCV_TO_VIEWPOINT


def branch_string(branch: str, insertion_depth: float, tracking_state: str, frame: int) -> str:
    """The ``Branch`` STRING message's text (see the module docstring)."""
    return (f"branch={branch};insertion_depth={insertion_depth:.4f};"
            f"tracking_state={tracking_state};frame={frame}")


@dataclass
class IgtlStats:
    """What the sender did: poses sent (written to the connection: the one or two
    written just before a server closes it are lost with it, as TCP tells the
    sender only at the next write), poses skipped while no server was there (or
    dropped from a full queue, or whose write failed), connections made, connections
    lost."""

    sent: int = 0
    skipped: int = 0
    connects: int = 0
    disconnects: int = 0


class IgtlSender:
    """Sends packed OpenIGTLink messages to ``host:port`` from a background thread.

    ``warn`` gets one line per event a user should see (not reachable, connected,
    connection lost). ``connect_timeout_s`` bounds one connection attempt.
    """

    def __init__(self, host: str, port: int, warn: Callable[[str], None],
                 connect_timeout_s: float = 1.0, max_backoff_s: float = 8.0) -> None:
        self.host, self.port = host, port
        self.warn = warn
        self.connect_timeout_s = connect_timeout_s
        self.max_backoff_s = max_backoff_s
        self.stats = IgtlStats()
        self._queue: deque[tuple[bytes, bool]] = deque()  # (packed, ends a pose)
        self._cond = threading.Condition()
        self._connected = False
        self._closing = False
        self._last_error = ""
        self._thread = threading.Thread(target=self._run, name="igtl-sender", daemon=True)
        self._thread.start()

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        with self._cond:
            return self._connected

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the first connection; whether there is one."""
        with self._cond:
            return self._cond.wait_for(lambda: self._connected or self._closing,
                                       timeout=timeout_s) and self._connected

    def send(self, messages: list[bytes]) -> bool:
        """Queue one pose's packed messages; False (counted as skipped) when no server
        is connected. Never blocks."""
        with self._cond:
            if not self._connected or self._closing:
                self.stats.skipped += 1
                return False
            while len(self._queue) + len(messages) > MAX_QUEUED and self._queue:
                _, ends = self._queue.popleft()
                if ends:
                    self.stats.skipped += 1
            for i, m in enumerate(messages):
                self._queue.append((m, i == len(messages) - 1))
            self._cond.notify_all()
        return True

    def close(self, timeout_s: float = 2.0) -> IgtlStats:
        """Send what is queued (up to ``timeout_s``), then stop; returns the stats."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue and self._connected and time.monotonic() < deadline:
                self._cond.wait(0.05)
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        return self.stats

    # -- the sender thread -------------------------------------------------------
    def _wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; False when closing."""
        with self._cond:
            self._cond.wait_for(lambda: self._closing, timeout=seconds)
            return not self._closing

    def _connect(self) -> socket.socket | None:
        try:
            sock = socket.create_connection((self.host, self.port), self.connect_timeout_s)
        except OSError as e:
            self._last_error = str(e)
            return None
        sock.settimeout(2.0)
        return sock

    def _run(self) -> None:
        backoff = 0.5
        warned = False
        while True:
            with self._cond:
                if self._closing:
                    return
            sock = self._connect()
            if sock is None:
                if not warned:
                    self.warn(f"warning: OpenIGTLink server {self.where} not reachable "
                              f"({self._last_error}); poses are not sent to it, retrying "
                              f"with backoff up to {self.max_backoff_s:.0f} s")
                    warned = True
                if not self._wait(backoff):
                    return
                backoff = min(self.max_backoff_s, backoff * 2)
                continue
            backoff, warned = 0.5, False
            with self._cond:
                self._connected = True
                self.stats.connects += 1
                self._cond.notify_all()
            self.warn(f"OpenIGTLink: connected to {self.where}")
            lost = self._pump(sock)
            sock.close()
            with self._cond:
                self._connected = False
                dropped = sum(ends for _, ends in self._queue)
                self.stats.skipped += dropped
                self._queue.clear()
                if self._closing:
                    return
                self.stats.disconnects += 1
            self.warn(f"warning: OpenIGTLink server {self.where} closed the connection "
                      f"({lost}); tracking goes on, reconnecting")

    def _pump(self, sock: socket.socket) -> str:
        """Send queued messages until the connection fails (returns why) or the
        sender closes."""
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._queue or self._closing, timeout=0.5)
                if self._closing and not self._queue:
                    return "closing"
                item = self._queue.popleft() if self._queue else None
            if item is None:
                if _peer_closed(sock):
                    return "closed by the server"
                continue
            data, ends = item
            try:
                sock.sendall(data)
            except OSError as e:
                if ends:
                    with self._cond:
                        self.stats.skipped += 1
                return str(e) or type(e).__name__
            if ends:
                with self._cond:
                    self.stats.sent += 1
                    self._cond.notify_all()


def _peer_closed(sock: socket.socket) -> bool:
    """True when the server has closed its end (a read returns EOF); data it sends
    (Slicer may send STATUS or its own transforms) is read and ignored."""
    try:
        sock.setblocking(False)
        try:
            data = sock.recv(65536)
        finally:
            sock.settimeout(2.0)
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True
    return data == b""


class IgtlPoses:
    """The ``Track`` stream's answers as OpenIGTLink messages: the session's map
    orientation from its SessionStatus, then per pose the TRANSFORMs ``Scope`` and
    ``ScopeCamera`` and the STRING ``Branch``, in frame order (a pose for a frame at or
    before the last one sent, as after a resume, is not sent again)."""

    def __init__(self, sender: IgtlSender) -> None:
        self.sender = sender
        self.orientation: str | None = None
        self.last_frame = -1

    def status(self, s: tracking_pb2.SessionStatus) -> None:
        if s.state not in ("ready", "resumed"):
            return  # the session's map, and so its orientation, is set when it opens
        orientation = s.map_orientation or None
        if orientation not in ("RAS", "LPS"):
            raise UsageError(
                "--igtl: the session's map has no patient orientation (centerline.json "
                "'orientation' is null), so its poses cannot be converted to 3D Slicer's "
                "RAS; upload the map with its orientation (RAS or LPS)")
        self.orientation = orientation

    def pose(self, p: tracking_pb2.PoseUpdate) -> None:
        if self.orientation is None or int(p.frame) <= self.last_frame:
            return
        self.last_frame = int(p.frame)
        matrix = to_ras(pose_from_proto(p.pose).matrix, self.orientation)
        t = float(time.time())
        transform = pyigtl.TransformMessage(matrix, timestamp=t, device_name=TRANSFORM_DEVICE)
        camera = pyigtl.TransformMessage(scope_camera(matrix), timestamp=t,
                                         device_name=CAMERA_DEVICE)
        text = pyigtl.StringMessage(branch_string(p.branch, p.insertion_depth,
                                                  p.tracking_state, int(p.frame)),
                                    timestamp=t, device_name=STRING_DEVICE)
        self.sender.send([transform.pack(), camera.pack(), text.pack()])
