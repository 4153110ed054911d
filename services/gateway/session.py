"""A ``Track`` session: one patient, one camera, one tracker whose perception and
registration are the internal services and whose semantic loop calls the vlm
service (:mod:`services.gateway.stages`).

:func:`open_session` validates the ``OpenSession`` message completely before
anything is built, so that a bad request is refused with a message naming the
field and nothing is left behind.
"""

from __future__ import annotations

import base64
import json
import math
import re
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import grpc
from google.protobuf.message import DecodeError

from breathvl.airway.map import AirwayMap
from breathvl.errors import BreathVLError, InvalidCheckpoint, UnknownBranch
from breathvl.geometry import Intrinsics
from breathvl.io.optics import ScopeOptics
from breathvl.perception.stage import Perception
from breathvl.registration.options import (
    OPTIMIZER_NAMES,
)
from breathvl.registration.stage import Registrar
from breathvl.tracking.methods import DEFAULT_METHOD, Method, get_method
from breathvl.tracking.run import semantic_schedule
from breathvl.tracking.strategy import UnsupportedOption
from breathvl.tracking.tracker import Tracker, TrackerSettings
from breathvl_wire.v1 import (
    common_pb2,
    registration_pb2_grpc,
    semantic_pb2,
    semantic_pb2_grpc,
    tracking_pb2,
)
from services.common import wire
from services.common.grpc_server import channel
from services.common.lru import BuildCache
from services.common.maps import MapStore
from services.common.patients import UnknownPatient, check_patient_id
from services.gateway.camera import SessionCamera
from services.gateway.checkpoints import CheckpointStore
from services.gateway.local_stages import LocalStages
from services.gateway.recordings import Recording
from services.gateway.settings import GatewaySettings
from services.gateway.stages import (
    PerceptionAhead,
    RemotePerception,
    RemoteRegistrar,
    RemoteSemanticBackend,
)

SCHEDULES = ("live", "replay")
BACKPRESSURE = ("drop", "wait")
OPTIMIZERS = OPTIMIZER_NAMES
MAX_FPS = 240.0
CHECKPOINT_FORMAT = 1
PREPARE_TIMEOUT_S = 120.0
"""How long the vlm service may take to build a session's semantic backend (the
atlas of a map it has no cache of: seconds to tens of seconds)."""
_SESSION_ID = re.compile(r"[0-9a-f]{32}")

class InvalidSession(BreathVLError, ValueError):
    """An ``OpenSession`` message that cannot open a session (names the field)."""


class SessionNotFound(BreathVLError):
    """A resume of a session that has no checkpoint (it closed normally, its
    checkpoint expired, or it never existed): NOT_FOUND."""


class MapVersionGone(BreathVLError):
    """A resume of a session whose map version is no longer stored:
    FAILED_PRECONDITION."""


class Downstream:
    """The gateway's channels to the internal services and its map cache."""

    def __init__(self, settings: GatewaySettings, store: MapStore) -> None:
        self.settings = settings
        self.store = store
        tls, ca = settings.internal_tls, settings.tls_ca
        self.perception = channel(settings.perception_target, tls=tls, ca=ca)
        self.registration = channel(settings.registration_target, tls=tls, ca=ca)
        self.vlm = channel(settings.vlm_target, tls=tls, ca=ca)
        self.maps: BuildCache[AirwayMap] = BuildCache(4)
        self.local = LocalStages(settings) if settings.stages == "local" else None

    def map(self, patient_id: str, version: int) -> AirwayMap:
        return self.maps.get((patient_id, version), lambda: self.store.get(patient_id, version)[0])

    def prepare(self, map_ref: common_pb2.MapRef, camera: SessionCamera, registers: bool,
                semantic: bool, self_context: bool) -> grpc.Future | None:
        """Ask the services to load the map and build the backend now, without
        waiting: the first frames then need not wait for it. Returns the vlm
        service's Prepare call (None without a semantic loop): done when the
        session's semantic backend is built (:class:`RemoteSemanticBackend` holds
        its proposals until then). A failure here shows on the first frame's own
        call."""
        if registers:
            registration_pb2_grpc.RegistrationStub(self.registration).Prepare.future(
                map_ref, timeout=120)
        if not semantic:
            return None
        # the camera (and optics) the session's semantic calls send
        future: grpc.Future = semantic_pb2_grpc.SemanticStub(self.vlm).Prepare.future(
            semantic_pb2.PrepareRequest(map=map_ref, camera=camera.working_message,
                                        self_context=self_context, **camera.optics_fields),
            timeout=PREPARE_TIMEOUT_S)
        return future

    def close(self) -> None:
        for ch in (self.perception, self.registration, self.vlm):
            ch.close()


@dataclass
class Session:
    """One open ``Track`` session and its counters."""

    id: str
    patient_id: str
    version: int
    method: Method
    camera: SessionCamera
    fps: float
    schedule: str
    max_pending: int
    backpressure: str
    tracker: Tracker
    perception: PerceptionAhead
    semantic: RemoteSemanticBackend | None
    frames_tracked: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    proposals: int = 0
    last_index: int | None = None
    semantic_available: bool = True
    semantic_message: str = ""
    stage_status: dict[str, str] = field(default_factory=dict)
    opened_with: bytes = b""  # the OpenSession it was opened with, serialized
    lease: str = ""  # this stream's hold on the session's checkpoint
    resumed: bool = False
    checkpointed_at: int = 0  # frames_tracked at the last checkpoint
    recording: Recording | None = None  # options.record: the session's recording
    recording_state: dict[str, Any] | None = None  # a resumed session's, from its checkpoint

    @property
    def intrinsics(self) -> Intrinsics:
        """The camera of the frames as sent (after a real scope's crop)."""
        return self.camera.intrinsics

    @property
    def optics(self) -> ScopeOptics | None:
        """A real scope's optics: frames are cropped to ``optics.crop``."""
        return self.camera.optics

    def status(self, state: str, message: str = "") -> tracking_pb2.SessionStatus:
        return tracking_pb2.SessionStatus(
            session_id=self.id, state=state, semantic_available=self.semantic_available,
            message=message or self.semantic_message, frames_tracked=self.frames_tracked,
            frames_dropped=self.frames_dropped, frames_rejected=self.frames_rejected,
            proposals=self.proposals, map_version=self.version, method=self.method.name,
            last_frame=self.last_index,
            map_orientation=self.tracker.tree.orientation or "",
            recording_id=self.recording.id if self.recording is not None else "")

    def checkpoint(self) -> bytes:
        """The session's checkpoint (JSON, UTF-8; no frames): who and what it tracks,
        the OpenSession it was opened with, its counters and the tracker's state
        (:meth:`~breathvl.tracking.tracker.Tracker.checkpoint`)."""
        return json.dumps({
            "format": CHECKPOINT_FORMAT, "session_id": self.id, "patient_id": self.patient_id,
            "map_version": self.version, "saved_at": time.time(),
            "open": base64.b64encode(self.opened_with).decode("ascii"),
            "counters": {"frames_tracked": self.frames_tracked,
                         "frames_dropped": self.frames_dropped,
                         "frames_rejected": self.frames_rejected, "proposals": self.proposals},
            "last_index": self.last_index,
            "recording": None if self.recording is None else self.recording.position(),
            "tracker": self.tracker.checkpoint()}, separators=(",", ":")).encode()

    def close(self) -> None:
        self.tracker.close()
        self.perception.close()


@dataclass(frozen=True)
class SessionOptions:
    """The validated ``OpenSession.options``, defaults filled in.

    Attributes:
        schedule: the semantic loop, ``live`` or ``replay``.
        every, delay: the replay schedule in frames (None = the paper's 240 ms).
        max_pending: frames received and not yet tracked, at most.
        backpressure: ``drop`` or ``wait`` when ``max_pending`` frames wait.
        tracker: the tracker's settings: the motion context ablation and the
            registration (optimizer and budget; grid and rolls at their defaults).
    """

    schedule: str
    every: int | None
    delay: int | None
    max_pending: int
    backpressure: str
    tracker: TrackerSettings

    @property
    def live(self) -> bool:
        return self.schedule == "live"


def session_options(msg: tracking_pb2.OpenSession, settings: GatewaySettings,
                    method: Method) -> SessionOptions:
    """The options of ``msg`` for ``method``. Raises InvalidSession naming the bad
    field (an option the method does not take among them)."""
    o = msg.options
    backpressure = o.backpressure or "drop"
    if backpressure not in BACKPRESSURE:
        raise InvalidSession(f"options.backpressure must be one of {', '.join(BACKPRESSURE)}, "
                             f"got {backpressure!r}")
    schedule = o.semantic_schedule or "live"
    if schedule not in SCHEDULES:
        raise InvalidSession(f"options.semantic_schedule must be one of {', '.join(SCHEDULES)}, "
                             f"got {schedule!r}")
    if o.optimizer and o.optimizer not in OPTIMIZERS:
        raise InvalidSession(f"options.optimizer must be one of {', '.join(OPTIMIZERS)}, "
                             f"got {o.optimizer!r}")
    if o.max_evaluations > 1000:
        raise InvalidSession("options.max_evaluations must be at most 1000")
    pending = o.max_pending_frames or settings.max_pending_frames
    if pending > 256:
        raise InvalidSession("options.max_pending_frames must be at most 256")
    try:
        tracker = method.with_options(TrackerSettings(use_motion_context=not o.no_motion_context),
                                      optimizer=o.optimizer or None,
                                      max_evaluations=o.max_evaluations or None)
    except UnsupportedOption as e:
        raise InvalidSession(f"options.{e}") from None
    return SessionOptions(
        schedule=schedule, every=o.semantic_every or None, delay=o.semantic_delay or None,
        max_pending=pending, backpressure=backpressure, tracker=tracker)


def open_session(msg: tracking_pb2.OpenSession, downstream: Downstream,
                 version: int | None = None, session_id: str | None = None) -> Session:
    """Validate ``msg`` and build its session. Raises InvalidPatientId, UnknownPatient,
    InvalidSession (ValueError). ``version`` and ``session_id`` are a resumed
    session's (None: ``msg``'s map version resolved, a new id)."""
    if msg.resume_session_id:
        raise InvalidSession("resume_session_id: use resume_session")
    settings = downstream.settings
    patient_id = check_patient_id(msg.patient_id)
    try:
        method = get_method(msg.method or DEFAULT_METHOD)
    except BreathVLError as e:
        raise InvalidSession(f"method: {e}") from None
    if not msg.HasField("camera"):
        raise InvalidSession("camera: the session needs the scope's intrinsics")
    try:
        k = wire.intrinsics_from_proto(msg.camera)
    except ValueError as e:
        raise InvalidSession(f"camera: {e}") from None
    if not (math.isfinite(msg.fps) and 0.0 < msg.fps <= MAX_FPS):
        raise InvalidSession(f"fps must be in (0, {MAX_FPS:g}], got {msg.fps}")
    options = session_options(msg, settings, method)
    optics = None
    if msg.HasField("optics"):
        try:
            optics = wire.optics_from_proto(msg.optics, k.width, k.height)
        except ValueError as e:
            raise InvalidSession(str(e)) from None
        if method.semantic and optics.fov_radius(k.width, k.height, (k.cx, k.cy)) <= 0:
            # the atlas samples the field of view about the principal point
            # (breathvl.tracking.methods.scope_backend_options refuses the same)
            raise InvalidSession("optics.fov: the camera's principal point lies outside "
                                 "the scope's field of view (camera and optics.fov "
                                 "disagree)")
    start = None
    if msg.HasField("start"):
        try:
            start = wire.start_from_proto(msg.start)
        except ValueError as e:
            raise InvalidSession(str(e)) from None
    if version is None:
        version = downstream.store.resolve(patient_id, msg.map_version)
    amap = downstream.map(patient_id, version)
    if start is not None:
        try:
            start.check(amap.tree)
        except UnknownBranch as e:
            raise InvalidSession(f"start.branch: {e} (version {version})") from None

    map_ref = common_pb2.MapRef(patient_id=patient_id, version=version)
    camera = SessionCamera.of(k, optics)
    inner: Perception
    registrar: Registrar | None = None
    if downstream.local is not None:
        try:
            inner, registrar = downstream.local.build(amap, camera, method, options.tracker)
        except ValueError as e:  # a field of view that leaves too few grid cells
            raise InvalidSession(f"optics.fov: {e}") from None
    else:
        if method.registers:
            weights, registration = method.registration(options.tracker)
            try:
                registrar = RemoteRegistrar(downstream.registration, map_ref, camera, weights,
                                            settings.stage_timeout_s, registration)
            except ValueError as e:  # a field of view that leaves too few grid cells
                raise InvalidSession(f"optics.fov: {e}") from None
        inner = RemotePerception(downstream.perception, camera, settings.stage_timeout_s)
    ready = downstream.prepare(map_ref, camera,
                               registers=method.registers and downstream.local is None,
                               semantic=method.semantic, self_context=method.self_context)
    semantic = None
    loop = None
    if method.semantic:
        # live: no proposal (a status says why) until the vlm service has built the
        # backend; replay: its proposals wait for it (the poses are breathvl track's)
        semantic = RemoteSemanticBackend(downstream.vlm, map_ref, camera,
                                         settings.semantic_timeout_s,
                                         self_context=method.self_context, ready=ready,
                                         wait_ready=not options.live)
        # replay: the vlm service answers while the next frames are tracked
        loop = semantic_schedule(semantic, method, msg.fps, live=options.live,
                                 every=options.every, delay=options.delay, overlap=True)
    # a real scope's optics (as build_tracker applies them): the perception and vlm
    # services build the stages for them; the registrar sends the depth grid with the
    # cells outside the field of view as NaN
    perception = PerceptionAhead(inner, limit=options.max_pending)
    tracker = Tracker(amap, k, method, perception, registrar=registrar, schedule=loop,
                      settings=options.tracker, start=start)
    return Session(id=session_id or uuid.uuid4().hex, patient_id=patient_id, version=version,
                   method=method, camera=camera, fps=float(msg.fps), schedule=options.schedule,
                   max_pending=options.max_pending, backpressure=options.backpressure,
                   tracker=tracker, perception=perception, semantic=semantic,
                   opened_with=msg.SerializeToString(), lease=CheckpointStore.new_lease())


def _differing_fields(resume: tracking_pb2.OpenSession,
                      original: tracking_pb2.OpenSession) -> list[str]:
    """The fields set in ``resume`` (other than resume_session_id) whose value
    differs from ``original``'s."""
    return [f.name for f, value in resume.ListFields()
            if f.name != "resume_session_id" and getattr(original, f.name) != value]


def resume_session(msg: tracking_pb2.OpenSession, downstream: Downstream,
                   checkpoints: CheckpointStore) -> Session:
    """The session ``msg.resume_session_id`` continued from its checkpoint, under a
    new lease (a stream still holding it stops at its next checkpoint). Raises
    InvalidPatientId, InvalidSession, SessionNotFound, MapVersionGone,
    redis.RedisError."""
    session_id = msg.resume_session_id
    if not _SESSION_ID.fullmatch(session_id):
        raise InvalidSession("resume_session_id must be a session id as SessionStatus "
                             "gives it (32 hexadecimal digits)")
    patient_id = check_patient_id(msg.patient_id)
    raw = checkpoints.load(session_id)
    if raw is None:
        raise SessionNotFound(
            f"session {session_id} cannot be resumed: it has no checkpoint (it closed "
            f"normally, or nothing resumed it within {checkpoints.ttl_s} s)")
    try:
        ck = json.loads(raw)
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format {ck.get('format')!r}")
        original = tracking_pb2.OpenSession.FromString(base64.b64decode(ck["open"]))
        version = int(ck["map_version"])
        counters = ck["counters"]
    except (ValueError, KeyError, TypeError, DecodeError) as e:
        raise SessionNotFound(f"session {session_id} cannot be resumed: its checkpoint "
                              f"is unreadable ({e})") from None
    if ck.get("patient_id") != patient_id:
        raise InvalidSession(f"patient_id: session {session_id} is not a session of this "
                             "patient")
    differing = _differing_fields(msg, original)
    if differing:
        raise InvalidSession(f"{', '.join(differing)}: a resumed session keeps the settings "
                             "it was opened with; leave these unset or send the original "
                             "values")
    try:
        downstream.store.resolve(patient_id, version)
    except UnknownPatient:
        raise MapVersionGone(f"session {session_id} cannot be resumed: its airway map "
                             f"(version {version}) is no longer stored") from None
    session = open_session(original, downstream, version=version, session_id=session_id)
    try:
        session.tracker.restore(ck["tracker"])
    except InvalidCheckpoint as e:
        session.close()
        raise SessionNotFound(f"session {session_id} cannot be resumed: {e}") from None
    session.frames_tracked = int(counters["frames_tracked"])
    session.frames_dropped = int(counters["frames_dropped"])
    session.frames_rejected = int(counters["frames_rejected"])
    session.proposals = int(counters["proposals"])
    last = ck.get("last_index")
    session.last_index = None if last is None else int(last)
    session.resumed = True
    recording = ck.get("recording")
    session.recording_state = dict(recording) if isinstance(recording, dict) else None
    if checkpoints.claim(session_id, session.lease) is None:
        session.close()
        raise SessionNotFound(f"session {session_id} cannot be resumed: its checkpoint "
                              "expired or was deleted while resuming")
    return session
