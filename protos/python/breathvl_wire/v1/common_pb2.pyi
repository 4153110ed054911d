from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("w", "x", "y", "z")
    W_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    w: float
    x: float
    y: float
    z: float
    def __init__(self, w: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("position", "orientation", "rotation")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    position: Vec3
    orientation: Quaternion
    rotation: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, position: _Optional[_Union[Vec3, _Mapping]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ..., rotation: _Optional[_Iterable[float]] = ...) -> None: ...

class CameraIntrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height", "distortion")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., distortion: _Optional[_Iterable[float]] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("height", "width", "rgb")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    rgb: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., rgb: _Optional[bytes] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class DepthMap(_message.Message):
    __slots__ = ("height", "width", "float32")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    FLOAT32_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    float32: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., float32: _Optional[bytes] = ...) -> None: ...

class DepthResponse(_message.Message):
    __slots__ = ("distance", "incidence", "ray")
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    INCIDENCE_FIELD_NUMBER: _ClassVar[int]
    RAY_FIELD_NUMBER: _ClassVar[int]
    distance: float
    incidence: float
    ray: float
    def __init__(self, distance: _Optional[float] = ..., incidence: _Optional[float] = ..., ray: _Optional[float] = ...) -> None: ...

class Landmark(_message.Message):
    __slots__ = ("name", "x", "y", "visibility", "source")
    NAME_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    VISIBILITY_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    name: str
    x: float
    y: float
    visibility: float
    source: str
    def __init__(self, name: _Optional[str] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., visibility: _Optional[float] = ..., source: _Optional[str] = ...) -> None: ...

class Lumen(_message.Message):
    __slots__ = ("index", "x", "y", "area", "level", "parent", "darkness")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    AREA_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    PARENT_FIELD_NUMBER: _ClassVar[int]
    DARKNESS_FIELD_NUMBER: _ClassVar[int]
    index: int
    x: float
    y: float
    area: float
    level: int
    parent: int
    darkness: float
    def __init__(self, index: _Optional[int] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., area: _Optional[float] = ..., level: _Optional[int] = ..., parent: _Optional[int] = ..., darkness: _Optional[float] = ...) -> None: ...

class MotionContext(_message.Message):
    __slots__ = ("branches",)
    BRANCHES_FIELD_NUMBER: _ClassVar[int]
    branches: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, branches: _Optional[_Iterable[str]] = ...) -> None: ...

class ProposedLandmark(_message.Message):
    __slots__ = ("name", "x", "y")
    NAME_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    name: str
    x: float
    y: float
    def __init__(self, name: _Optional[str] = ..., x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class SemanticProposal(_message.Message):
    __slots__ = ("branch", "insertion_depth", "landmarks", "description", "confidence", "frame", "latency_ms", "backend", "rejected", "branch_posterior", "has_branch_posterior", "branch_insertion_depth")
    class BranchPosteriorEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    class BranchInsertionDepthEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    INSERTION_DEPTH_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    BRANCH_POSTERIOR_FIELD_NUMBER: _ClassVar[int]
    HAS_BRANCH_POSTERIOR_FIELD_NUMBER: _ClassVar[int]
    BRANCH_INSERTION_DEPTH_FIELD_NUMBER: _ClassVar[int]
    branch: str
    insertion_depth: float
    landmarks: _containers.RepeatedCompositeFieldContainer[ProposedLandmark]
    description: str
    confidence: float
    frame: int
    latency_ms: float
    backend: str
    rejected: str
    branch_posterior: _containers.ScalarMap[str, float]
    has_branch_posterior: bool
    branch_insertion_depth: _containers.ScalarMap[str, float]
    def __init__(self, branch: _Optional[str] = ..., insertion_depth: _Optional[float] = ..., landmarks: _Optional[_Iterable[_Union[ProposedLandmark, _Mapping]]] = ..., description: _Optional[str] = ..., confidence: _Optional[float] = ..., frame: _Optional[int] = ..., latency_ms: _Optional[float] = ..., backend: _Optional[str] = ..., rejected: _Optional[str] = ..., branch_posterior: _Optional[_Mapping[str, float]] = ..., has_branch_posterior: _Optional[bool] = ..., branch_insertion_depth: _Optional[_Mapping[str, float]] = ...) -> None: ...

class CostWeights(_message.Message):
    __slots__ = ("depth", "landmarks", "centerline", "barrier")
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    CENTERLINE_FIELD_NUMBER: _ClassVar[int]
    BARRIER_FIELD_NUMBER: _ClassVar[int]
    depth: float
    landmarks: float
    centerline: float
    barrier: float
    def __init__(self, depth: _Optional[float] = ..., landmarks: _Optional[float] = ..., centerline: _Optional[float] = ..., barrier: _Optional[float] = ...) -> None: ...

class Vec2(_message.Message):
    __slots__ = ("x", "y")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class PixelRect(_message.Message):
    __slots__ = ("x", "y", "width", "height")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    x: int
    y: int
    width: int
    height: int
    def __init__(self, x: _Optional[int] = ..., y: _Optional[int] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class ScopeOptics(_message.Message):
    __slots__ = ("crop", "fov", "vignetting", "not_estimated")
    class NotEstimatedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    CROP_FIELD_NUMBER: _ClassVar[int]
    FOV_FIELD_NUMBER: _ClassVar[int]
    VIGNETTING_FIELD_NUMBER: _ClassVar[int]
    NOT_ESTIMATED_FIELD_NUMBER: _ClassVar[int]
    crop: PixelRect
    fov: FieldOfView
    vignetting: Vignetting
    not_estimated: _containers.ScalarMap[str, str]
    def __init__(self, crop: _Optional[_Union[PixelRect, _Mapping]] = ..., fov: _Optional[_Union[FieldOfView, _Mapping]] = ..., vignetting: _Optional[_Union[Vignetting, _Mapping]] = ..., not_estimated: _Optional[_Mapping[str, str]] = ...) -> None: ...

class FieldOfView(_message.Message):
    __slots__ = ("kind", "circle", "points", "mask_png")
    KIND_FIELD_NUMBER: _ClassVar[int]
    CIRCLE_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    MASK_PNG_FIELD_NUMBER: _ClassVar[int]
    kind: str
    circle: FovCircle
    points: _containers.RepeatedCompositeFieldContainer[Vec2]
    mask_png: bytes
    def __init__(self, kind: _Optional[str] = ..., circle: _Optional[_Union[FovCircle, _Mapping]] = ..., points: _Optional[_Iterable[_Union[Vec2, _Mapping]]] = ..., mask_png: _Optional[bytes] = ...) -> None: ...

class FovCircle(_message.Message):
    __slots__ = ("cx", "cy", "r")
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    cx: float
    cy: float
    r: float
    def __init__(self, cx: _Optional[float] = ..., cy: _Optional[float] = ..., r: _Optional[float] = ...) -> None: ...

class Vignetting(_message.Message):
    __slots__ = ("centre", "radii_px", "gain", "frames")
    CENTRE_FIELD_NUMBER: _ClassVar[int]
    RADII_PX_FIELD_NUMBER: _ClassVar[int]
    GAIN_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    centre: Vec2
    radii_px: _containers.RepeatedScalarFieldContainer[float]
    gain: _containers.RepeatedScalarFieldContainer[float]
    frames: int
    def __init__(self, centre: _Optional[_Union[Vec2, _Mapping]] = ..., radii_px: _Optional[_Iterable[float]] = ..., gain: _Optional[_Iterable[float]] = ..., frames: _Optional[int] = ...) -> None: ...

class MapRef(_message.Message):
    __slots__ = ("patient_id", "version")
    PATIENT_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    patient_id: str
    version: int
    def __init__(self, patient_id: _Optional[str] = ..., version: _Optional[int] = ...) -> None: ...
