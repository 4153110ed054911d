from . import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PrepareMapResponse(_message.Message):
    __slots__ = ("map_version", "load_ms")
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    LOAD_MS_FIELD_NUMBER: _ClassVar[int]
    map_version: int
    load_ms: float
    def __init__(self, map_version: _Optional[int] = ..., load_ms: _Optional[float] = ...) -> None: ...

class RegisterRequest(_message.Message):
    __slots__ = ("map", "camera", "depth", "depth_response", "landmarks", "initial", "reorient", "weights", "render_width", "optimizer", "max_evaluations", "reorient_rolls", "depth_sampling")
    MAP_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_RESPONSE_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    INITIAL_FIELD_NUMBER: _ClassVar[int]
    REORIENT_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    RENDER_WIDTH_FIELD_NUMBER: _ClassVar[int]
    OPTIMIZER_FIELD_NUMBER: _ClassVar[int]
    MAX_EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    REORIENT_ROLLS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SAMPLING_FIELD_NUMBER: _ClassVar[int]
    map: _common_pb2.MapRef
    camera: _common_pb2.CameraIntrinsics
    depth: _common_pb2.DepthMap
    depth_response: _common_pb2.DepthResponse
    landmarks: _containers.RepeatedCompositeFieldContainer[_common_pb2.Landmark]
    initial: _common_pb2.Pose
    reorient: bool
    weights: _common_pb2.CostWeights
    render_width: int
    optimizer: str
    max_evaluations: int
    reorient_rolls: int
    depth_sampling: str
    def __init__(self, map: _Optional[_Union[_common_pb2.MapRef, _Mapping]] = ..., camera: _Optional[_Union[_common_pb2.CameraIntrinsics, _Mapping]] = ..., depth: _Optional[_Union[_common_pb2.DepthMap, _Mapping]] = ..., depth_response: _Optional[_Union[_common_pb2.DepthResponse, _Mapping]] = ..., landmarks: _Optional[_Iterable[_Union[_common_pb2.Landmark, _Mapping]]] = ..., initial: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., reorient: _Optional[bool] = ..., weights: _Optional[_Union[_common_pb2.CostWeights, _Mapping]] = ..., render_width: _Optional[int] = ..., optimizer: _Optional[str] = ..., max_evaluations: _Optional[int] = ..., reorient_rolls: _Optional[int] = ..., depth_sampling: _Optional[str] = ...) -> None: ...

class RegisterResponse(_message.Message):
    __slots__ = ("pose", "cost", "initial_cost", "evaluations", "latency_ms", "map_version", "landmarks")
    POSE_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    INITIAL_COST_FIELD_NUMBER: _ClassVar[int]
    EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    pose: _common_pb2.Pose
    cost: float
    initial_cost: float
    evaluations: int
    latency_ms: float
    map_version: int
    landmarks: _containers.RepeatedCompositeFieldContainer[_common_pb2.Landmark]
    def __init__(self, pose: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., cost: _Optional[float] = ..., initial_cost: _Optional[float] = ..., evaluations: _Optional[int] = ..., latency_ms: _Optional[float] = ..., map_version: _Optional[int] = ..., landmarks: _Optional[_Iterable[_Union[_common_pb2.Landmark, _Mapping]]] = ...) -> None: ...

class RegisterHypothesesRequest(_message.Message):
    __slots__ = ("map", "camera", "depth", "depth_response", "landmarks", "poses", "prior_cost", "refine", "max_evaluations", "weights", "render_width", "refine_prior", "depth_sampling")
    MAP_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_RESPONSE_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    PRIOR_COST_FIELD_NUMBER: _ClassVar[int]
    REFINE_FIELD_NUMBER: _ClassVar[int]
    MAX_EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    RENDER_WIDTH_FIELD_NUMBER: _ClassVar[int]
    REFINE_PRIOR_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SAMPLING_FIELD_NUMBER: _ClassVar[int]
    map: _common_pb2.MapRef
    camera: _common_pb2.CameraIntrinsics
    depth: _common_pb2.DepthMap
    depth_response: _common_pb2.DepthResponse
    landmarks: _containers.RepeatedCompositeFieldContainer[_common_pb2.Landmark]
    poses: _containers.RepeatedCompositeFieldContainer[_common_pb2.Pose]
    prior_cost: _containers.RepeatedScalarFieldContainer[float]
    refine: int
    max_evaluations: int
    weights: _common_pb2.CostWeights
    render_width: int
    refine_prior: RefinePrior
    depth_sampling: str
    def __init__(self, map: _Optional[_Union[_common_pb2.MapRef, _Mapping]] = ..., camera: _Optional[_Union[_common_pb2.CameraIntrinsics, _Mapping]] = ..., depth: _Optional[_Union[_common_pb2.DepthMap, _Mapping]] = ..., depth_response: _Optional[_Union[_common_pb2.DepthResponse, _Mapping]] = ..., landmarks: _Optional[_Iterable[_Union[_common_pb2.Landmark, _Mapping]]] = ..., poses: _Optional[_Iterable[_Union[_common_pb2.Pose, _Mapping]]] = ..., prior_cost: _Optional[_Iterable[float]] = ..., refine: _Optional[int] = ..., max_evaluations: _Optional[int] = ..., weights: _Optional[_Union[_common_pb2.CostWeights, _Mapping]] = ..., render_width: _Optional[int] = ..., refine_prior: _Optional[_Union[RefinePrior, _Mapping]] = ..., depth_sampling: _Optional[str] = ...) -> None: ...

class RotationPrior(_message.Message):
    __slots__ = ("rotation", "weight")
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    rotation: _containers.RepeatedScalarFieldContainer[float]
    weight: float
    def __init__(self, rotation: _Optional[_Iterable[float]] = ..., weight: _Optional[float] = ...) -> None: ...

class RefinePrior(_message.Message):
    __slots__ = ("rotations", "position", "position_weight")
    ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    POSITION_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    rotations: _containers.RepeatedCompositeFieldContainer[RotationPrior]
    position: _common_pb2.Vec3
    position_weight: float
    def __init__(self, rotations: _Optional[_Iterable[_Union[RotationPrior, _Mapping]]] = ..., position: _Optional[_Union[_common_pb2.Vec3, _Mapping]] = ..., position_weight: _Optional[float] = ...) -> None: ...

class RegisteredPose(_message.Message):
    __slots__ = ("pose", "cost", "initial_cost", "evaluations")
    POSE_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    INITIAL_COST_FIELD_NUMBER: _ClassVar[int]
    EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    pose: _common_pb2.Pose
    cost: float
    initial_cost: float
    evaluations: int
    def __init__(self, pose: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., cost: _Optional[float] = ..., initial_cost: _Optional[float] = ..., evaluations: _Optional[int] = ...) -> None: ...

class RegisterHypothesesResponse(_message.Message):
    __slots__ = ("costs", "refined_index", "refined", "latency_ms", "map_version", "landmarks")
    COSTS_FIELD_NUMBER: _ClassVar[int]
    REFINED_INDEX_FIELD_NUMBER: _ClassVar[int]
    REFINED_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    costs: _containers.RepeatedScalarFieldContainer[float]
    refined_index: _containers.RepeatedScalarFieldContainer[int]
    refined: _containers.RepeatedCompositeFieldContainer[RegisteredPose]
    latency_ms: float
    map_version: int
    landmarks: _containers.RepeatedCompositeFieldContainer[_common_pb2.Landmark]
    def __init__(self, costs: _Optional[_Iterable[float]] = ..., refined_index: _Optional[_Iterable[int]] = ..., refined: _Optional[_Iterable[_Union[RegisteredPose, _Mapping]]] = ..., latency_ms: _Optional[float] = ..., map_version: _Optional[int] = ..., landmarks: _Optional[_Iterable[_Union[_common_pb2.Landmark, _Mapping]]] = ...) -> None: ...
