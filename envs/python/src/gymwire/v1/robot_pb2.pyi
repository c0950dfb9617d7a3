from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class EStopRequest(_message.Message):
    __slots__ = ("reason",)
    REASON_FIELD_NUMBER: _ClassVar[int]
    reason: str
    def __init__(self, reason: _Optional[str] = ...) -> None: ...

class RearmRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class RobotEvents(_message.Message):
    __slots__ = ("watchdog", "estops", "aborted_trials", "driver_faults", "refused", "position_limit", "velocity_limit", "torque_clamped")
    WATCHDOG_FIELD_NUMBER: _ClassVar[int]
    ESTOPS_FIELD_NUMBER: _ClassVar[int]
    ABORTED_TRIALS_FIELD_NUMBER: _ClassVar[int]
    DRIVER_FAULTS_FIELD_NUMBER: _ClassVar[int]
    REFUSED_FIELD_NUMBER: _ClassVar[int]
    POSITION_LIMIT_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_LIMIT_FIELD_NUMBER: _ClassVar[int]
    TORQUE_CLAMPED_FIELD_NUMBER: _ClassVar[int]
    watchdog: int
    estops: int
    aborted_trials: int
    driver_faults: int
    refused: int
    position_limit: int
    velocity_limit: int
    torque_clamped: int
    def __init__(self, watchdog: _Optional[int] = ..., estops: _Optional[int] = ..., aborted_trials: _Optional[int] = ..., driver_faults: _Optional[int] = ..., refused: _Optional[int] = ..., position_limit: _Optional[int] = ..., velocity_limit: _Optional[int] = ..., torque_clamped: _Optional[int] = ...) -> None: ...

class LoopTiming(_message.Message):
    __slots__ = ("ticks", "overruns", "jitter_p50_us", "jitter_p99_us", "jitter_max_us")
    TICKS_FIELD_NUMBER: _ClassVar[int]
    OVERRUNS_FIELD_NUMBER: _ClassVar[int]
    JITTER_P50_US_FIELD_NUMBER: _ClassVar[int]
    JITTER_P99_US_FIELD_NUMBER: _ClassVar[int]
    JITTER_MAX_US_FIELD_NUMBER: _ClassVar[int]
    ticks: int
    overruns: int
    jitter_p50_us: float
    jitter_p99_us: float
    jitter_max_us: float
    def __init__(self, ticks: _Optional[int] = ..., overruns: _Optional[int] = ..., jitter_p50_us: _Optional[float] = ..., jitter_p99_us: _Optional[float] = ..., jitter_max_us: _Optional[float] = ...) -> None: ...

class RobotStatus(_message.Message):
    __slots__ = ("mode", "estop_latched", "tick", "q", "qd", "torque", "events", "timing", "trials_done", "last_trial_end", "last_trial_steps")
    MODE_FIELD_NUMBER: _ClassVar[int]
    ESTOP_LATCHED_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    QD_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    EVENTS_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    TRIALS_DONE_FIELD_NUMBER: _ClassVar[int]
    LAST_TRIAL_END_FIELD_NUMBER: _ClassVar[int]
    LAST_TRIAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    mode: str
    estop_latched: bool
    tick: int
    q: _containers.RepeatedScalarFieldContainer[float]
    qd: _containers.RepeatedScalarFieldContainer[float]
    torque: _containers.RepeatedScalarFieldContainer[float]
    events: RobotEvents
    timing: LoopTiming
    trials_done: int
    last_trial_end: str
    last_trial_steps: int
    def __init__(self, mode: _Optional[str] = ..., estop_latched: _Optional[bool] = ..., tick: _Optional[int] = ..., q: _Optional[_Iterable[float]] = ..., qd: _Optional[_Iterable[float]] = ..., torque: _Optional[_Iterable[float]] = ..., events: _Optional[_Union[RobotEvents, _Mapping]] = ..., timing: _Optional[_Union[LoopTiming, _Mapping]] = ..., trials_done: _Optional[int] = ..., last_trial_end: _Optional[str] = ..., last_trial_steps: _Optional[int] = ...) -> None: ...
