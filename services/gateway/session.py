"""A ``Track`` session: one patient, one camera, one tracker whose perception and
registration are the internal services and whose semantic loop calls the vlm
service (:mod:`services.gateway.stages`).

:func:`open_session` validates the ``OpenSession`` message completely before
anything is built, so that a bad request is refused with a message naming the
field and nothing is left behind.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field, replace

from breathvl import wire
from breathvl.airway.map import AirwayMap
from breathvl.errors import BreathVLError, UnknownBranch
from breathvl.geometry import Intrinsics
from breathvl.registration.options import (
    DEFAULT_REGISTRATION,
    OPTIMIZER_NAMES,
    RegistrationOptions,
)
from breathvl.tracking.methods import DEFAULT_METHOD, Method, get_method
from breathvl.tracking.run import semantic_schedule
from breathvl.tracking.tracker import Tracker, TrackerSettings, registration_for
from breathvl.v1 import (
    common_pb2,
    registration_pb2_grpc,
    semantic_pb2,
    semantic_pb2_grpc,
    tracking_pb2,
)
from services.common.grpc_server import channel
from services.common.lru import BuildCache
from services.common.maps import MapStore
from services.common.patients import check_patient_id
from services.gateway.settings import GatewaySettings
from services.gateway.stages import RemotePerception, RemoteRegistrar, RemoteSemanticBackend

SCHEDULES = ("live", "replay")
BACKPRESSURE = ("drop", "wait")
OPTIMIZERS = OPTIMIZER_NAMES
MAX_FPS = 240.0

class InvalidSession(BreathVLError, ValueError):
    """An ``OpenSession`` message that cannot open a session (names the field)."""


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

    def map(self, patient_id: str, version: int) -> AirwayMap:
        return self.maps.get((patient_id, version), lambda: self.store.get(patient_id, version)[0])

    def prepare(self, map_ref: common_pb2.MapRef, camera: common_pb2.CameraIntrinsics,
                registers: bool, semantic: bool, self_context: bool) -> None:
        """Ask the services to load the map and build the backend now, without
        waiting: the first frames then need not wait for it. A failure here shows
        on the first frame's own call."""
        if registers:
            registration_pb2_grpc.RegistrationStub(self.registration).Prepare.future(
                map_ref, timeout=120)
        if semantic:
            semantic_pb2_grpc.SemanticStub(self.vlm).Prepare.future(
                semantic_pb2.PrepareRequest(map=map_ref, camera=camera,
                                            self_context=self_context), timeout=120)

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
    intrinsics: Intrinsics
    fps: float
    schedule: str
    max_pending: int
    backpressure: str
    tracker: Tracker
    semantic: RemoteSemanticBackend | None
    frames_tracked: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    proposals: int = 0
    last_index: int | None = None
    semantic_available: bool = True
    semantic_message: str = ""
    stage_status: dict[str, str] = field(default_factory=dict)

    def status(self, state: str, message: str = "") -> tracking_pb2.SessionStatus:
        return tracking_pb2.SessionStatus(
            session_id=self.id, state=state, semantic_available=self.semantic_available,
            message=message or self.semantic_message, frames_tracked=self.frames_tracked,
            frames_dropped=self.frames_dropped, frames_rejected=self.frames_rejected,
            proposals=self.proposals, map_version=self.version, method=self.method.name)

    def close(self) -> None:
        self.tracker.close()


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


def session_options(msg: tracking_pb2.OpenSession, settings: GatewaySettings) -> SessionOptions:
    """The options of ``msg``. Raises InvalidSession naming the bad field."""
    o = msg.options
    backpressure = o.backpressure or "drop"
    if backpressure not in BACKPRESSURE:
        raise InvalidSession(f"options.backpressure must be one of {', '.join(BACKPRESSURE)}, "
                             f"got {backpressure!r}")
    schedule = o.semantic_schedule or "live"
    if schedule not in SCHEDULES:
        raise InvalidSession(f"options.semantic_schedule must be one of {', '.join(SCHEDULES)}, "
                             f"got {schedule!r}")
    optimizer = o.optimizer or DEFAULT_REGISTRATION.optimizer
    if optimizer not in OPTIMIZERS:
        raise InvalidSession(f"options.optimizer must be one of {', '.join(OPTIMIZERS)}, "
                             f"got {optimizer!r}")
    if o.max_evaluations > 1000:
        raise InvalidSession("options.max_evaluations must be at most 1000")
    pending = o.max_pending_frames or settings.max_pending_frames
    if pending > 256:
        raise InvalidSession("options.max_pending_frames must be at most 256")
    registration = RegistrationOptions(
        optimizer=optimizer,
        max_evaluations=o.max_evaluations or DEFAULT_REGISTRATION.max_evaluations)
    return SessionOptions(
        schedule=schedule, every=o.semantic_every or None, delay=o.semantic_delay or None,
        max_pending=pending, backpressure=backpressure,
        tracker=TrackerSettings(use_motion_context=not o.no_motion_context,
                                registration=registration))


def open_session(msg: tracking_pb2.OpenSession, downstream: Downstream) -> Session:
    """Validate ``msg`` and build its session. Raises InvalidPatientId, UnknownPatient,
    InvalidSession (ValueError)."""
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
    options = session_options(msg, settings)
    if method.navigates and msg.options.optimizer:
        raise InvalidSession(f"options.optimizer is an option of the paper's methods; "
                             f"{method.name} refines its hypotheses with its own search")
    if method.navigates and msg.options.max_evaluations:
        options = replace(options, tracker=replace(options.tracker, navigator=replace(
            options.tracker.navigator, max_evaluations=msg.options.max_evaluations)))
    start = None
    if msg.HasField("start"):
        try:
            start = wire.start_from_proto(msg.start)
        except ValueError as e:
            raise InvalidSession(str(e)) from None
    version = downstream.store.resolve(patient_id, msg.map_version)
    amap = downstream.map(patient_id, version)
    if start is not None:
        try:
            start.check(amap.tree)
        except UnknownBranch as e:
            raise InvalidSession(f"start.branch: {e} (version {version})") from None

    map_ref = common_pb2.MapRef(patient_id=patient_id, version=version)
    camera = wire.intrinsics_to_proto(k)
    registrar = None
    if method.registers:
        weights, registration = registration_for(method, options.tracker)
        registrar = RemoteRegistrar(downstream.registration, map_ref, camera, weights,
                                    settings.stage_timeout_s, registration)
    semantic = None
    loop = None
    if method.semantic:
        semantic = RemoteSemanticBackend(downstream.vlm, map_ref, camera,
                                         settings.semantic_timeout_s,
                                         self_context=method.self_context)
        loop = semantic_schedule(semantic, method, msg.fps, live=options.live,
                                 every=options.every, delay=options.delay)
    downstream.prepare(map_ref, camera, registers=method.registers,
                       semantic=method.semantic, self_context=method.self_context)
    perception = RemotePerception(downstream.perception, camera, settings.stage_timeout_s)
    tracker = Tracker(amap, k, method, perception, registrar=registrar, schedule=loop,
                      settings=options.tracker, start=start)
    return Session(id=uuid.uuid4().hex, patient_id=patient_id, version=version, method=method,
                   intrinsics=k, fps=float(msg.fps), schedule=options.schedule,
                   max_pending=options.max_pending, backpressure=options.backpressure,
                   tracker=tracker, semantic=semantic)
