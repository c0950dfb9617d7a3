from gymwire.v1 import env_pb2 as _env_pb2
from gymwire.v1 import rollout_pb2 as _rollout_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Status(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class SessionRequest(_message.Message):
    __slots__ = ("id", "open", "reset", "step", "reset_batch", "step_batch", "rollout", "render", "get_state", "set_state", "close", "attr")
    ID_FIELD_NUMBER: _ClassVar[int]
    OPEN_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    RESET_BATCH_FIELD_NUMBER: _ClassVar[int]
    STEP_BATCH_FIELD_NUMBER: _ClassVar[int]
    ROLLOUT_FIELD_NUMBER: _ClassVar[int]
    RENDER_FIELD_NUMBER: _ClassVar[int]
    GET_STATE_FIELD_NUMBER: _ClassVar[int]
    SET_STATE_FIELD_NUMBER: _ClassVar[int]
    CLOSE_FIELD_NUMBER: _ClassVar[int]
    ATTR_FIELD_NUMBER: _ClassVar[int]
    id: int
    open: _env_pb2.OpenRequest
    reset: _env_pb2.ResetRequest
    step: _env_pb2.StepRequest
    reset_batch: _env_pb2.ResetBatchRequest
    step_batch: _env_pb2.StepBatchRequest
    rollout: _rollout_pb2.RolloutRequest
    render: _env_pb2.RenderRequest
    get_state: _env_pb2.GetStateRequest
    set_state: _env_pb2.SetStateRequest
    close: _env_pb2.CloseRequest
    attr: _env_pb2.EnvAttrRequest
    def __init__(self, id: _Optional[int] = ..., open: _Optional[_Union[_env_pb2.OpenRequest, _Mapping]] = ..., reset: _Optional[_Union[_env_pb2.ResetRequest, _Mapping]] = ..., step: _Optional[_Union[_env_pb2.StepRequest, _Mapping]] = ..., reset_batch: _Optional[_Union[_env_pb2.ResetBatchRequest, _Mapping]] = ..., step_batch: _Optional[_Union[_env_pb2.StepBatchRequest, _Mapping]] = ..., rollout: _Optional[_Union[_rollout_pb2.RolloutRequest, _Mapping]] = ..., render: _Optional[_Union[_env_pb2.RenderRequest, _Mapping]] = ..., get_state: _Optional[_Union[_env_pb2.GetStateRequest, _Mapping]] = ..., set_state: _Optional[_Union[_env_pb2.SetStateRequest, _Mapping]] = ..., close: _Optional[_Union[_env_pb2.CloseRequest, _Mapping]] = ..., attr: _Optional[_Union[_env_pb2.EnvAttrRequest, _Mapping]] = ...) -> None: ...

class SessionResponse(_message.Message):
    __slots__ = ("id", "error", "open", "reset", "step", "reset_batch", "step_batch", "rollout", "render", "get_state", "set_state", "close", "attr")
    ID_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    OPEN_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    RESET_BATCH_FIELD_NUMBER: _ClassVar[int]
    STEP_BATCH_FIELD_NUMBER: _ClassVar[int]
    ROLLOUT_FIELD_NUMBER: _ClassVar[int]
    RENDER_FIELD_NUMBER: _ClassVar[int]
    GET_STATE_FIELD_NUMBER: _ClassVar[int]
    SET_STATE_FIELD_NUMBER: _ClassVar[int]
    CLOSE_FIELD_NUMBER: _ClassVar[int]
    ATTR_FIELD_NUMBER: _ClassVar[int]
    id: int
    error: Status
    open: _env_pb2.OpenResponse
    reset: _env_pb2.ResetResponse
    step: _env_pb2.StepResponse
    reset_batch: _env_pb2.ResetBatchResponse
    step_batch: _env_pb2.StepBatchResponse
    rollout: _rollout_pb2.RolloutResponse
    render: _env_pb2.RenderResponse
    get_state: _env_pb2.GetStateResponse
    set_state: _env_pb2.SetStateResponse
    close: _env_pb2.CloseResponse
    attr: _env_pb2.EnvAttrResponse
    def __init__(self, id: _Optional[int] = ..., error: _Optional[_Union[Status, _Mapping]] = ..., open: _Optional[_Union[_env_pb2.OpenResponse, _Mapping]] = ..., reset: _Optional[_Union[_env_pb2.ResetResponse, _Mapping]] = ..., step: _Optional[_Union[_env_pb2.StepResponse, _Mapping]] = ..., reset_batch: _Optional[_Union[_env_pb2.ResetBatchResponse, _Mapping]] = ..., step_batch: _Optional[_Union[_env_pb2.StepBatchResponse, _Mapping]] = ..., rollout: _Optional[_Union[_rollout_pb2.RolloutResponse, _Mapping]] = ..., render: _Optional[_Union[_env_pb2.RenderResponse, _Mapping]] = ..., get_state: _Optional[_Union[_env_pb2.GetStateResponse, _Mapping]] = ..., set_state: _Optional[_Union[_env_pb2.SetStateResponse, _Mapping]] = ..., close: _Optional[_Union[_env_pb2.CloseResponse, _Mapping]] = ..., attr: _Optional[_Union[_env_pb2.EnvAttrResponse, _Mapping]] = ...) -> None: ...

class CallRequest(_message.Message):
    __slots__ = ("session_id", "request")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    request: SessionRequest
    def __init__(self, session_id: _Optional[str] = ..., request: _Optional[_Union[SessionRequest, _Mapping]] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...
