from . import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TrackRequest(_message.Message):
    __slots__ = ("open", "frame")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    open: OpenSession
    frame: Frame
    def __init__(self, open: _Optional[_Union[OpenSession, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ...) -> None: ...

class OpenSession(_message.Message):
    __slots__ = ("patient_id", "map_version", "camera", "fps", "method", "options", "start", "resume_session_id", "optics")
    PATIENT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    RESUME_SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    OPTICS_FIELD_NUMBER: _ClassVar[int]
    patient_id: str
    map_version: int
    camera: _common_pb2.CameraIntrinsics
    fps: float
    method: str
    options: SessionOptions
    start: TrackStart
    resume_session_id: str
    optics: _common_pb2.ScopeOptics
    def __init__(self, patient_id: _Optional[str] = ..., map_version: _Optional[int] = ..., camera: _Optional[_Union[_common_pb2.CameraIntrinsics, _Mapping]] = ..., fps: _Optional[float] = ..., method: _Optional[str] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ..., start: _Optional[_Union[TrackStart, _Mapping]] = ..., resume_session_id: _Optional[str] = ..., optics: _Optional[_Union[_common_pb2.ScopeOptics, _Mapping]] = ...) -> None: ...

class TrackStart(_message.Message):
    __slots__ = ("branch", "pose")
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    branch: BranchStart
    pose: _common_pb2.Pose
    def __init__(self, branch: _Optional[_Union[BranchStart, _Mapping]] = ..., pose: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ...) -> None: ...

class BranchStart(_message.Message):
    __slots__ = ("branch", "insertion_depth")
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    INSERTION_DEPTH_FIELD_NUMBER: _ClassVar[int]
    branch: str
    insertion_depth: float
    def __init__(self, branch: _Optional[str] = ..., insertion_depth: _Optional[float] = ...) -> None: ...

class SessionOptions(_message.Message):
    __slots__ = ("semantic_schedule", "semantic_every", "semantic_delay", "optimizer", "max_evaluations", "max_pending_frames", "no_motion_context", "backpressure", "record")
    SEMANTIC_SCHEDULE_FIELD_NUMBER: _ClassVar[int]
    SEMANTIC_EVERY_FIELD_NUMBER: _ClassVar[int]
    SEMANTIC_DELAY_FIELD_NUMBER: _ClassVar[int]
    OPTIMIZER_FIELD_NUMBER: _ClassVar[int]
    MAX_EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_PENDING_FRAMES_FIELD_NUMBER: _ClassVar[int]
    NO_MOTION_CONTEXT_FIELD_NUMBER: _ClassVar[int]
    BACKPRESSURE_FIELD_NUMBER: _ClassVar[int]
    RECORD_FIELD_NUMBER: _ClassVar[int]
    semantic_schedule: str
    semantic_every: int
    semantic_delay: int
    optimizer: str
    max_evaluations: int
    max_pending_frames: int
    no_motion_context: bool
    backpressure: str
    record: bool
    def __init__(self, semantic_schedule: _Optional[str] = ..., semantic_every: _Optional[int] = ..., semantic_delay: _Optional[int] = ..., optimizer: _Optional[str] = ..., max_evaluations: _Optional[int] = ..., max_pending_frames: _Optional[int] = ..., no_motion_context: _Optional[bool] = ..., backpressure: _Optional[str] = ..., record: _Optional[bool] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("image", "index", "timestamp")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    image: _common_pb2.Image
    index: int
    timestamp: float
    def __init__(self, image: _Optional[_Union[_common_pb2.Image, _Mapping]] = ..., index: _Optional[int] = ..., timestamp: _Optional[float] = ...) -> None: ...

class TrackResponse(_message.Message):
    __slots__ = ("pose", "proposal", "status", "error")
    POSE_FIELD_NUMBER: _ClassVar[int]
    PROPOSAL_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    pose: PoseUpdate
    proposal: _common_pb2.SemanticProposal
    status: SessionStatus
    error: FrameError
    def __init__(self, pose: _Optional[_Union[PoseUpdate, _Mapping]] = ..., proposal: _Optional[_Union[_common_pb2.SemanticProposal, _Mapping]] = ..., status: _Optional[_Union[SessionStatus, _Mapping]] = ..., error: _Optional[_Union[FrameError, _Mapping]] = ...) -> None: ...

class PoseUpdate(_message.Message):
    __slots__ = ("frame", "timestamp", "pose", "branch", "insertion_depth", "semantic_valid", "cost", "latency_ms", "status", "landmarks", "tracking_state", "confidence", "position_spread_mm")
    class LatencyMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    FRAME_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    INSERTION_DEPTH_FIELD_NUMBER: _ClassVar[int]
    SEMANTIC_VALID_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    TRACKING_STATE_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    POSITION_SPREAD_MM_FIELD_NUMBER: _ClassVar[int]
    frame: int
    timestamp: float
    pose: _common_pb2.Pose
    branch: str
    insertion_depth: float
    semantic_valid: bool
    cost: float
    latency_ms: _containers.ScalarMap[str, float]
    status: str
    landmarks: _containers.RepeatedCompositeFieldContainer[_common_pb2.Landmark]
    tracking_state: str
    confidence: float
    position_spread_mm: float
    def __init__(self, frame: _Optional[int] = ..., timestamp: _Optional[float] = ..., pose: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., branch: _Optional[str] = ..., insertion_depth: _Optional[float] = ..., semantic_valid: _Optional[bool] = ..., cost: _Optional[float] = ..., latency_ms: _Optional[_Mapping[str, float]] = ..., status: _Optional[str] = ..., landmarks: _Optional[_Iterable[_Union[_common_pb2.Landmark, _Mapping]]] = ..., tracking_state: _Optional[str] = ..., confidence: _Optional[float] = ..., position_spread_mm: _Optional[float] = ...) -> None: ...

class SessionStatus(_message.Message):
    __slots__ = ("session_id", "state", "semantic_available", "message", "frames_tracked", "frames_dropped", "frames_rejected", "proposals", "map_version", "method", "last_frame", "map_orientation", "recording_id")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    SEMANTIC_AVAILABLE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_TRACKED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_REJECTED_FIELD_NUMBER: _ClassVar[int]
    PROPOSALS_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    LAST_FRAME_FIELD_NUMBER: _ClassVar[int]
    MAP_ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    RECORDING_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    state: str
    semantic_available: bool
    message: str
    frames_tracked: int
    frames_dropped: int
    frames_rejected: int
    proposals: int
    map_version: int
    method: str
    last_frame: int
    map_orientation: str
    recording_id: str
    def __init__(self, session_id: _Optional[str] = ..., state: _Optional[str] = ..., semantic_available: _Optional[bool] = ..., message: _Optional[str] = ..., frames_tracked: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., frames_rejected: _Optional[int] = ..., proposals: _Optional[int] = ..., map_version: _Optional[int] = ..., method: _Optional[str] = ..., last_frame: _Optional[int] = ..., map_orientation: _Optional[str] = ..., recording_id: _Optional[str] = ...) -> None: ...

class FrameError(_message.Message):
    __slots__ = ("frame", "code", "message")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    frame: int
    code: str
    message: str
    def __init__(self, frame: _Optional[int] = ..., code: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...
