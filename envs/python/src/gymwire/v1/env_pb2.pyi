from gymwire.v1 import space_pb2 as _space_pb2
from gymwire.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ActionBoundsPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACTION_BOUNDS_UNSPECIFIED: _ClassVar[ActionBoundsPolicy]
    ACTION_BOUNDS_REJECT: _ClassVar[ActionBoundsPolicy]
    ACTION_BOUNDS_CLIP: _ClassVar[ActionBoundsPolicy]

class AutoresetMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    AUTORESET_MODE_UNSPECIFIED: _ClassVar[AutoresetMode]
    AUTORESET_MODE_NEXT_STEP: _ClassVar[AutoresetMode]
    AUTORESET_MODE_SAME_STEP: _ClassVar[AutoresetMode]
    AUTORESET_MODE_DISABLED: _ClassVar[AutoresetMode]

class AttrOp(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ATTR_OP_UNSPECIFIED: _ClassVar[AttrOp]
    ATTR_OP_CALL: _ClassVar[AttrOp]
    ATTR_OP_GET: _ClassVar[AttrOp]
    ATTR_OP_SET: _ClassVar[AttrOp]
ACTION_BOUNDS_UNSPECIFIED: ActionBoundsPolicy
ACTION_BOUNDS_REJECT: ActionBoundsPolicy
ACTION_BOUNDS_CLIP: ActionBoundsPolicy
AUTORESET_MODE_UNSPECIFIED: AutoresetMode
AUTORESET_MODE_NEXT_STEP: AutoresetMode
AUTORESET_MODE_SAME_STEP: AutoresetMode
AUTORESET_MODE_DISABLED: AutoresetMode
ATTR_OP_UNSPECIFIED: AttrOp
ATTR_OP_CALL: AttrOp
ATTR_OP_GET: AttrOp
ATTR_OP_SET: AttrOp

class EnvSpec(_message.Message):
    __slots__ = ("id", "observation_space", "action_space", "dt", "max_episode_steps", "render_modes", "render_fps", "metadata_json", "reward_threshold", "nondeterministic")
    ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_SPACE_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    MAX_EPISODE_STEPS_FIELD_NUMBER: _ClassVar[int]
    RENDER_MODES_FIELD_NUMBER: _ClassVar[int]
    RENDER_FPS_FIELD_NUMBER: _ClassVar[int]
    METADATA_JSON_FIELD_NUMBER: _ClassVar[int]
    REWARD_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    NONDETERMINISTIC_FIELD_NUMBER: _ClassVar[int]
    id: str
    observation_space: _space_pb2.Space
    action_space: _space_pb2.Space
    dt: float
    max_episode_steps: int
    render_modes: _containers.RepeatedScalarFieldContainer[str]
    render_fps: float
    metadata_json: str
    reward_threshold: float
    nondeterministic: bool
    def __init__(self, id: _Optional[str] = ..., observation_space: _Optional[_Union[_space_pb2.Space, _Mapping]] = ..., action_space: _Optional[_Union[_space_pb2.Space, _Mapping]] = ..., dt: _Optional[float] = ..., max_episode_steps: _Optional[int] = ..., render_modes: _Optional[_Iterable[str]] = ..., render_fps: _Optional[float] = ..., metadata_json: _Optional[str] = ..., reward_threshold: _Optional[float] = ..., nondeterministic: _Optional[bool] = ...) -> None: ...

class HandshakeRequest(_message.Message):
    __slots__ = ("protocol_version", "env_id")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    protocol_version: int
    env_id: str
    def __init__(self, protocol_version: _Optional[int] = ..., env_id: _Optional[str] = ...) -> None: ...

class HandshakeResponse(_message.Message):
    __slots__ = ("protocol_version", "capabilities", "spec", "num_envs", "max_num_envs", "action_bounds", "env_ids", "server", "max_message_bytes")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    CAPABILITIES_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    MAX_NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    ACTION_BOUNDS_FIELD_NUMBER: _ClassVar[int]
    ENV_IDS_FIELD_NUMBER: _ClassVar[int]
    SERVER_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    protocol_version: int
    capabilities: _containers.RepeatedScalarFieldContainer[str]
    spec: EnvSpec
    num_envs: int
    max_num_envs: int
    action_bounds: ActionBoundsPolicy
    env_ids: _containers.RepeatedScalarFieldContainer[str]
    server: str
    max_message_bytes: int
    def __init__(self, protocol_version: _Optional[int] = ..., capabilities: _Optional[_Iterable[str]] = ..., spec: _Optional[_Union[EnvSpec, _Mapping]] = ..., num_envs: _Optional[int] = ..., max_num_envs: _Optional[int] = ..., action_bounds: _Optional[_Union[ActionBoundsPolicy, str]] = ..., env_ids: _Optional[_Iterable[str]] = ..., server: _Optional[str] = ..., max_message_bytes: _Optional[int] = ...) -> None: ...

class OpenRequest(_message.Message):
    __slots__ = ("env_id", "num_envs", "autoreset_mode", "render_mode")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    AUTORESET_MODE_FIELD_NUMBER: _ClassVar[int]
    RENDER_MODE_FIELD_NUMBER: _ClassVar[int]
    env_id: str
    num_envs: int
    autoreset_mode: AutoresetMode
    render_mode: str
    def __init__(self, env_id: _Optional[str] = ..., num_envs: _Optional[int] = ..., autoreset_mode: _Optional[_Union[AutoresetMode, str]] = ..., render_mode: _Optional[str] = ...) -> None: ...

class OpenResponse(_message.Message):
    __slots__ = ("session_id", "handshake")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    HANDSHAKE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    handshake: HandshakeResponse
    def __init__(self, session_id: _Optional[str] = ..., handshake: _Optional[_Union[HandshakeResponse, _Mapping]] = ...) -> None: ...

class ResetRequest(_message.Message):
    __slots__ = ("index", "seed", "options", "wide_seed")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    WIDE_SEED_FIELD_NUMBER: _ClassVar[int]
    index: int
    seed: int
    options: _tensor_pb2.Dict
    wide_seed: bytes
    def __init__(self, index: _Optional[int] = ..., seed: _Optional[int] = ..., options: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ..., wide_seed: _Optional[bytes] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ("observation", "info")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    observation: _tensor_pb2.Value
    info: _tensor_pb2.Dict
    def __init__(self, observation: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ..., info: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("index", "action")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    index: int
    action: _tensor_pb2.Value
    def __init__(self, index: _Optional[int] = ..., action: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ...) -> None: ...

class StepResponse(_message.Message):
    __slots__ = ("observation", "reward", "terminated", "truncated", "info")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    observation: _tensor_pb2.Value
    reward: float
    terminated: bool
    truncated: bool
    info: _tensor_pb2.Dict
    def __init__(self, observation: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ..., reward: _Optional[float] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ..., info: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ...) -> None: ...

class ResetBatchRequest(_message.Message):
    __slots__ = ("seed", "seeds", "options", "reset_mask", "unseeded", "wide_seed", "wide_seeds")
    SEED_FIELD_NUMBER: _ClassVar[int]
    SEEDS_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    RESET_MASK_FIELD_NUMBER: _ClassVar[int]
    UNSEEDED_FIELD_NUMBER: _ClassVar[int]
    WIDE_SEED_FIELD_NUMBER: _ClassVar[int]
    WIDE_SEEDS_FIELD_NUMBER: _ClassVar[int]
    seed: int
    seeds: _containers.RepeatedScalarFieldContainer[int]
    options: _tensor_pb2.Dict
    reset_mask: _containers.RepeatedScalarFieldContainer[bool]
    unseeded: _containers.RepeatedScalarFieldContainer[bool]
    wide_seed: bytes
    wide_seeds: _containers.RepeatedScalarFieldContainer[bytes]
    def __init__(self, seed: _Optional[int] = ..., seeds: _Optional[_Iterable[int]] = ..., options: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ..., reset_mask: _Optional[_Iterable[bool]] = ..., unseeded: _Optional[_Iterable[bool]] = ..., wide_seed: _Optional[bytes] = ..., wide_seeds: _Optional[_Iterable[bytes]] = ...) -> None: ...

class ResetBatchResponse(_message.Message):
    __slots__ = ("observations", "infos")
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    INFOS_FIELD_NUMBER: _ClassVar[int]
    observations: _tensor_pb2.Value
    infos: _containers.RepeatedCompositeFieldContainer[_tensor_pb2.Dict]
    def __init__(self, observations: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ..., infos: _Optional[_Iterable[_Union[_tensor_pb2.Dict, _Mapping]]] = ...) -> None: ...

class StepBatchRequest(_message.Message):
    __slots__ = ("actions",)
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    actions: _tensor_pb2.Value
    def __init__(self, actions: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ...) -> None: ...

class StepBatchResponse(_message.Message):
    __slots__ = ("observations", "rewards", "terminated", "truncated", "infos")
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    INFOS_FIELD_NUMBER: _ClassVar[int]
    observations: _tensor_pb2.Value
    rewards: _containers.RepeatedScalarFieldContainer[float]
    terminated: _containers.RepeatedScalarFieldContainer[bool]
    truncated: _containers.RepeatedScalarFieldContainer[bool]
    infos: _containers.RepeatedCompositeFieldContainer[_tensor_pb2.Dict]
    def __init__(self, observations: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ..., rewards: _Optional[_Iterable[float]] = ..., terminated: _Optional[_Iterable[bool]] = ..., truncated: _Optional[_Iterable[bool]] = ..., infos: _Optional[_Iterable[_Union[_tensor_pb2.Dict, _Mapping]]] = ...) -> None: ...

class RenderRequest(_message.Message):
    __slots__ = ("index",)
    INDEX_FIELD_NUMBER: _ClassVar[int]
    index: int
    def __init__(self, index: _Optional[int] = ...) -> None: ...

class RenderResponse(_message.Message):
    __slots__ = ("frame",)
    FRAME_FIELD_NUMBER: _ClassVar[int]
    frame: _tensor_pb2.Tensor
    def __init__(self, frame: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...

class GetStateRequest(_message.Message):
    __slots__ = ("index",)
    INDEX_FIELD_NUMBER: _ClassVar[int]
    index: int
    def __init__(self, index: _Optional[int] = ...) -> None: ...

class GetStateResponse(_message.Message):
    __slots__ = ("state",)
    STATE_FIELD_NUMBER: _ClassVar[int]
    state: bytes
    def __init__(self, state: _Optional[bytes] = ...) -> None: ...

class SetStateRequest(_message.Message):
    __slots__ = ("index", "state")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    index: int
    state: bytes
    def __init__(self, index: _Optional[int] = ..., state: _Optional[bytes] = ...) -> None: ...

class SetStateResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class EnvAttrRequest(_message.Message):
    __slots__ = ("index", "name", "op", "args", "kwargs", "value")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    OP_FIELD_NUMBER: _ClassVar[int]
    ARGS_FIELD_NUMBER: _ClassVar[int]
    KWARGS_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    index: int
    name: str
    op: AttrOp
    args: _tensor_pb2.TupleValue
    kwargs: _tensor_pb2.Dict
    value: _tensor_pb2.Value
    def __init__(self, index: _Optional[int] = ..., name: _Optional[str] = ..., op: _Optional[_Union[AttrOp, str]] = ..., args: _Optional[_Union[_tensor_pb2.TupleValue, _Mapping]] = ..., kwargs: _Optional[_Union[_tensor_pb2.Dict, _Mapping]] = ..., value: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ...) -> None: ...

class EnvAttrResponse(_message.Message):
    __slots__ = ("value",)
    VALUE_FIELD_NUMBER: _ClassVar[int]
    value: _tensor_pb2.Value
    def __init__(self, value: _Optional[_Union[_tensor_pb2.Value, _Mapping]] = ...) -> None: ...

class CloseRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CloseResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...
