from gymwire.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class LinearGaussianController(_message.Message):
    __slots__ = ("gain", "bias", "chol")
    GAIN_FIELD_NUMBER: _ClassVar[int]
    BIAS_FIELD_NUMBER: _ClassVar[int]
    CHOL_FIELD_NUMBER: _ClassVar[int]
    gain: _tensor_pb2.Tensor
    bias: _tensor_pb2.Tensor
    chol: _tensor_pb2.Tensor
    def __init__(self, gain: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., bias: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., chol: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...

class RolloutSpec(_message.Message):
    __slots__ = ("reset_seed", "reset_options", "noise_values", "noise_seed", "controller")
    RESET_SEED_FIELD_NUMBER: _ClassVar[int]
    RESET_OPTIONS_FIELD_NUMBER: _ClassVar[int]
    NOISE_VALUES_FIELD_NUMBER: _ClassVar[int]
    NOISE_SEED_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    reset_seed: int
    reset_options: _tensor_pb2.Dict
    noise_values: _tensor_pb2.Tensor
    noise_seed: int
    controller: LinearGaussianController
    def __init__(self, reset_seed: _Optional[int] = ..., reset_options: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ..., noise_values: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., noise_seed: _Optional[int] = ..., controller: _Optional[_Union[LinearGaussianController, _Mapping]] = ...) -> None: ...

class RolloutRequest(_message.Message):
    __slots__ = ("controller", "rollouts", "horizon")
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    ROLLOUTS_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    controller: LinearGaussianController
    rollouts: _containers.RepeatedCompositeFieldContainer[RolloutSpec]
    horizon: int
    def __init__(self, controller: _Optional[_Union[LinearGaussianController, _Mapping]] = ..., rollouts: _Optional[_Iterable[_Union[RolloutSpec, _Mapping]]] = ..., horizon: _Optional[int] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("length", "states", "commanded_actions", "applied_actions", "rewards", "terminated", "truncated", "noise", "reset_info", "final_info", "index")
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    COMMANDED_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    APPLIED_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    NOISE_FIELD_NUMBER: _ClassVar[int]
    RESET_INFO_FIELD_NUMBER: _ClassVar[int]
    FINAL_INFO_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    length: int
    states: _tensor_pb2.Tensor
    commanded_actions: _tensor_pb2.Tensor
    applied_actions: _tensor_pb2.Tensor
    rewards: _containers.RepeatedScalarFieldContainer[float]
    terminated: bool
    truncated: bool
    noise: _tensor_pb2.Tensor
    reset_info: _tensor_pb2.Dict
    final_info: _tensor_pb2.Dict
    index: int
    def __init__(self, length: _Optional[int] = ..., states: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., commanded_actions: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., applied_actions: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., rewards: _Optional[_Iterable[float]] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ..., noise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., reset_info: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ..., final_info: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ..., index: _Optional[int] = ...) -> None: ...

class RolloutResponse(_message.Message):
    __slots__ = ("trajectories",)
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    def __init__(self, trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ...) -> None: ...
