from . import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PerceiveRequest(_message.Message):
    __slots__ = ("image", "camera", "optics", "optics_width", "optics_height")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    OPTICS_FIELD_NUMBER: _ClassVar[int]
    OPTICS_WIDTH_FIELD_NUMBER: _ClassVar[int]
    OPTICS_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    image: _common_pb2.Image
    camera: _common_pb2.CameraIntrinsics
    optics: _common_pb2.ScopeOptics
    optics_width: int
    optics_height: int
    def __init__(self, image: _Optional[_Union[_common_pb2.Image, _Mapping]] = ..., camera: _Optional[_Union[_common_pb2.CameraIntrinsics, _Mapping]] = ..., optics: _Optional[_Union[_common_pb2.ScopeOptics, _Mapping]] = ..., optics_width: _Optional[int] = ..., optics_height: _Optional[int] = ...) -> None: ...

class PerceiveResponse(_message.Message):
    __slots__ = ("depth", "depth_response", "depth_backend", "lumens", "landmarks", "latency_ms")
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_RESPONSE_FIELD_NUMBER: _ClassVar[int]
    DEPTH_BACKEND_FIELD_NUMBER: _ClassVar[int]
    LUMENS_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    depth: _common_pb2.DepthMap
    depth_response: _common_pb2.DepthResponse
    depth_backend: str
    lumens: _containers.RepeatedCompositeFieldContainer[_common_pb2.Lumen]
    landmarks: _containers.RepeatedCompositeFieldContainer[_common_pb2.Landmark]
    latency_ms: float
    def __init__(self, depth: _Optional[_Union[_common_pb2.DepthMap, _Mapping]] = ..., depth_response: _Optional[_Union[_common_pb2.DepthResponse, _Mapping]] = ..., depth_backend: _Optional[str] = ..., lumens: _Optional[_Iterable[_Union[_common_pb2.Lumen, _Mapping]]] = ..., landmarks: _Optional[_Iterable[_Union[_common_pb2.Landmark, _Mapping]]] = ..., latency_ms: _Optional[float] = ...) -> None: ...
