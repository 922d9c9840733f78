from google.protobuf import struct_pb2 as _struct_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Priority(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PRIORITY_UNSPECIFIED: _ClassVar[Priority]
    PRIORITY_REALTIME: _ClassVar[Priority]
    PRIORITY_BULK: _ClassVar[Priority]

class StatesEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    STATES_ENCODING_UNSPECIFIED: _ClassVar[StatesEncoding]
    STATES_ENCODING_PACKED: _ClassVar[StatesEncoding]
    STATES_ENCODING_FLOAT32_LE: _ClassVar[StatesEncoding]
PRIORITY_UNSPECIFIED: Priority
PRIORITY_REALTIME: Priority
PRIORITY_BULK: Priority
STATES_ENCODING_UNSPECIFIED: StatesEncoding
STATES_ENCODING_PACKED: StatesEncoding
STATES_ENCODING_FLOAT32_LE: StatesEncoding

class Goal(_message.Message):
    __slots__ = ("x", "y", "theta", "kappa0", "kappa_f")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    THETA_FIELD_NUMBER: _ClassVar[int]
    KAPPA0_FIELD_NUMBER: _ClassVar[int]
    KAPPA_F_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    theta: float
    kappa0: float
    kappa_f: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., theta: _Optional[float] = ..., kappa0: _Optional[float] = ..., kappa_f: _Optional[float] = ...) -> None: ...

class Vehicle(_message.Message):
    __slots__ = ("wheelbase_m", "max_steering_angle_rad")
    WHEELBASE_M_FIELD_NUMBER: _ClassVar[int]
    MAX_STEERING_ANGLE_RAD_FIELD_NUMBER: _ClassVar[int]
    wheelbase_m: float
    max_steering_angle_rad: float
    def __init__(self, wheelbase_m: _Optional[float] = ..., max_steering_angle_rad: _Optional[float] = ...) -> None: ...

class GenerateRequest(_message.Message):
    __slots__ = ("goals", "num_samples", "jacobians", "refine_steps", "vehicle", "timeout_ms", "priority", "request_id", "states_encoding")
    GOALS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    JACOBIANS_FIELD_NUMBER: _ClassVar[int]
    REFINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATES_ENCODING_FIELD_NUMBER: _ClassVar[int]
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    num_samples: int
    jacobians: bool
    refine_steps: int
    vehicle: Vehicle
    timeout_ms: float
    priority: Priority
    request_id: int
    states_encoding: StatesEncoding
    def __init__(self, goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., num_samples: _Optional[int] = ..., jacobians: _Optional[bool] = ..., refine_steps: _Optional[int] = ..., vehicle: _Optional[_Union[Vehicle, _Mapping]] = ..., timeout_ms: _Optional[float] = ..., priority: _Optional[_Union[Priority, str]] = ..., request_id: _Optional[int] = ..., states_encoding: _Optional[_Union[StatesEncoding, str]] = ...) -> None: ...

class Params(_message.Message):
    __slots__ = ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length_m")
    KAPPA0_FIELD_NUMBER: _ClassVar[int]
    KAPPA1_FIELD_NUMBER: _ClassVar[int]
    KAPPA2_FIELD_NUMBER: _ClassVar[int]
    KAPPA3_FIELD_NUMBER: _ClassVar[int]
    ARC_LENGTH_M_FIELD_NUMBER: _ClassVar[int]
    kappa0: float
    kappa1: float
    kappa2: float
    kappa3: float
    arc_length_m: float
    def __init__(self, kappa0: _Optional[float] = ..., kappa1: _Optional[float] = ..., kappa2: _Optional[float] = ..., kappa3: _Optional[float] = ..., arc_length_m: _Optional[float] = ...) -> None: ...

class States(_message.Message):
    __slots__ = ("s_m", "x_m", "y_m", "theta_rad", "kappa_per_m")
    S_M_FIELD_NUMBER: _ClassVar[int]
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    THETA_RAD_FIELD_NUMBER: _ClassVar[int]
    KAPPA_PER_M_FIELD_NUMBER: _ClassVar[int]
    s_m: _containers.RepeatedScalarFieldContainer[float]
    x_m: _containers.RepeatedScalarFieldContainer[float]
    y_m: _containers.RepeatedScalarFieldContainer[float]
    theta_rad: _containers.RepeatedScalarFieldContainer[float]
    kappa_per_m: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, s_m: _Optional[_Iterable[float]] = ..., x_m: _Optional[_Iterable[float]] = ..., y_m: _Optional[_Iterable[float]] = ..., theta_rad: _Optional[_Iterable[float]] = ..., kappa_per_m: _Optional[_Iterable[float]] = ...) -> None: ...

class EndpointError(_message.Message):
    __slots__ = ("x_m", "y_m", "theta_rad")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    THETA_RAD_FIELD_NUMBER: _ClassVar[int]
    x_m: float
    y_m: float
    theta_rad: float
    def __init__(self, x_m: _Optional[float] = ..., y_m: _Optional[float] = ..., theta_rad: _Optional[float] = ...) -> None: ...

class Jacobians(_message.Message):
    __slots__ = ("params", "states")
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    params: _containers.RepeatedScalarFieldContainer[float]
    states: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, params: _Optional[_Iterable[float]] = ..., states: _Optional[_Iterable[float]] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("params", "states", "endpoint_error", "in_domain", "feasible", "converged", "jacobians")
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    ENDPOINT_ERROR_FIELD_NUMBER: _ClassVar[int]
    IN_DOMAIN_FIELD_NUMBER: _ClassVar[int]
    FEASIBLE_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    JACOBIANS_FIELD_NUMBER: _ClassVar[int]
    params: Params
    states: States
    endpoint_error: EndpointError
    in_domain: bool
    feasible: bool
    converged: bool
    jacobians: Jacobians
    def __init__(self, params: _Optional[_Union[Params, _Mapping]] = ..., states: _Optional[_Union[States, _Mapping]] = ..., endpoint_error: _Optional[_Union[EndpointError, _Mapping]] = ..., in_domain: _Optional[bool] = ..., feasible: _Optional[bool] = ..., converged: _Optional[bool] = ..., jacobians: _Optional[_Union[Jacobians, _Mapping]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "compute_ms", "batch_rows")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_ROWS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    compute_ms: float
    batch_rows: int
    def __init__(self, queue_ms: _Optional[float] = ..., compute_ms: _Optional[float] = ..., batch_rows: _Optional[int] = ...) -> None: ...

class ModelRef(_message.Message):
    __slots__ = ("name", "version")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class GenerateResponse(_message.Message):
    __slots__ = ("model", "trajectories", "timing", "request_id", "states_float32_le", "num_samples")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATES_FLOAT32_LE_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    timing: Timing
    request_id: int
    states_float32_le: bytes
    num_samples: int
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., request_id: _Optional[int] = ..., states_float32_le: _Optional[bytes] = ..., num_samples: _Optional[int] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetModelResponse(_message.Message):
    __slots__ = ("model", "info")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    info: _struct_pb2.Struct
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., info: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ...) -> None: ...

class ComputeVjpRequest(_message.Message):
    __slots__ = ("goals", "num_samples", "state_cotangents", "refine_steps", "timeout_ms")
    GOALS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    STATE_COTANGENTS_FIELD_NUMBER: _ClassVar[int]
    REFINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    num_samples: int
    state_cotangents: _containers.RepeatedScalarFieldContainer[float]
    refine_steps: int
    timeout_ms: float
    def __init__(self, goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., num_samples: _Optional[int] = ..., state_cotangents: _Optional[_Iterable[float]] = ..., refine_steps: _Optional[int] = ..., timeout_ms: _Optional[float] = ...) -> None: ...

class ComputeVjpResponse(_message.Message):
    __slots__ = ("model", "goal_gradients")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    GOAL_GRADIENTS_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    goal_gradients: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., goal_gradients: _Optional[_Iterable[float]] = ...) -> None: ...
