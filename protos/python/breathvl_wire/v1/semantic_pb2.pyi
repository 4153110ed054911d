from . import common_pb2 as _common_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DescribeRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class DescribeResponse(_message.Message):
    __slots__ = ("backend", "model", "base_url", "prompt", "model_server")
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    BASE_URL_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    MODEL_SERVER_FIELD_NUMBER: _ClassVar[int]
    backend: str
    model: str
    base_url: str
    prompt: str
    model_server: str
    def __init__(self, backend: _Optional[str] = ..., model: _Optional[str] = ..., base_url: _Optional[str] = ..., prompt: _Optional[str] = ..., model_server: _Optional[str] = ...) -> None: ...

class PrepareRequest(_message.Message):
    __slots__ = ("map", "camera", "self_context", "optics", "optics_width", "optics_height")
    MAP_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    SELF_CONTEXT_FIELD_NUMBER: _ClassVar[int]
    OPTICS_FIELD_NUMBER: _ClassVar[int]
    OPTICS_WIDTH_FIELD_NUMBER: _ClassVar[int]
    OPTICS_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    map: _common_pb2.MapRef
    camera: _common_pb2.CameraIntrinsics
    self_context: bool
    optics: _common_pb2.ScopeOptics
    optics_width: int
    optics_height: int
    def __init__(self, map: _Optional[_Union[_common_pb2.MapRef, _Mapping]] = ..., camera: _Optional[_Union[_common_pb2.CameraIntrinsics, _Mapping]] = ..., self_context: _Optional[bool] = ..., optics: _Optional[_Union[_common_pb2.ScopeOptics, _Mapping]] = ..., optics_width: _Optional[int] = ..., optics_height: _Optional[int] = ...) -> None: ...

class PrepareResponse(_message.Message):
    __slots__ = ("backend", "build_ms")
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    BUILD_MS_FIELD_NUMBER: _ClassVar[int]
    backend: str
    build_ms: float
    def __init__(self, backend: _Optional[str] = ..., build_ms: _Optional[float] = ...) -> None: ...

class ProposeRequest(_message.Message):
    __slots__ = ("map", "camera", "image", "frame", "context", "has_context", "self_context", "optics", "optics_width", "optics_height")
    MAP_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_FIELD_NUMBER: _ClassVar[int]
    HAS_CONTEXT_FIELD_NUMBER: _ClassVar[int]
    SELF_CONTEXT_FIELD_NUMBER: _ClassVar[int]
    OPTICS_FIELD_NUMBER: _ClassVar[int]
    OPTICS_WIDTH_FIELD_NUMBER: _ClassVar[int]
    OPTICS_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    map: _common_pb2.MapRef
    camera: _common_pb2.CameraIntrinsics
    image: _common_pb2.Image
    frame: int
    context: _common_pb2.MotionContext
    has_context: bool
    self_context: bool
    optics: _common_pb2.ScopeOptics
    optics_width: int
    optics_height: int
    def __init__(self, map: _Optional[_Union[_common_pb2.MapRef, _Mapping]] = ..., camera: _Optional[_Union[_common_pb2.CameraIntrinsics, _Mapping]] = ..., image: _Optional[_Union[_common_pb2.Image, _Mapping]] = ..., frame: _Optional[int] = ..., context: _Optional[_Union[_common_pb2.MotionContext, _Mapping]] = ..., has_context: _Optional[bool] = ..., self_context: _Optional[bool] = ..., optics: _Optional[_Union[_common_pb2.ScopeOptics, _Mapping]] = ..., optics_width: _Optional[int] = ..., optics_height: _Optional[int] = ...) -> None: ...
