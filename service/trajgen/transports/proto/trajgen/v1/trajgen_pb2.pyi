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

class SpeedProfileKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SPEED_PROFILE_KIND_UNSPECIFIED: _ClassVar[SpeedProfileKind]
    SPEED_PROFILE_KIND_CONSTANT: _ClassVar[SpeedProfileKind]
    SPEED_PROFILE_KIND_TRAPEZOIDAL: _ClassVar[SpeedProfileKind]
    SPEED_PROFILE_KIND_LINEAR: _ClassVar[SpeedProfileKind]

class ProfileLimit(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PROFILE_LIMIT_NONE: _ClassVar[ProfileLimit]
    PROFILE_LIMIT_STEERING_RATE: _ClassVar[ProfileLimit]
    PROFILE_LIMIT_LATERAL_ACCEL: _ClassVar[ProfileLimit]
    PROFILE_LIMIT_LONGITUDINAL_ACCEL: _ClassVar[ProfileLimit]

class OptimizeStop(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OPTIMIZE_STOP_UNSPECIFIED: _ClassVar[OptimizeStop]
    OPTIMIZE_STOP_STEPS: _ClassVar[OptimizeStop]
    OPTIMIZE_STOP_TIME_BUDGET: _ClassVar[OptimizeStop]
    OPTIMIZE_STOP_CANCELLED: _ClassVar[OptimizeStop]
PRIORITY_UNSPECIFIED: Priority
PRIORITY_REALTIME: Priority
PRIORITY_BULK: Priority
STATES_ENCODING_UNSPECIFIED: StatesEncoding
STATES_ENCODING_PACKED: StatesEncoding
STATES_ENCODING_FLOAT32_LE: StatesEncoding
SPEED_PROFILE_KIND_UNSPECIFIED: SpeedProfileKind
SPEED_PROFILE_KIND_CONSTANT: SpeedProfileKind
SPEED_PROFILE_KIND_TRAPEZOIDAL: SpeedProfileKind
SPEED_PROFILE_KIND_LINEAR: SpeedProfileKind
PROFILE_LIMIT_NONE: ProfileLimit
PROFILE_LIMIT_STEERING_RATE: ProfileLimit
PROFILE_LIMIT_LATERAL_ACCEL: ProfileLimit
PROFILE_LIMIT_LONGITUDINAL_ACCEL: ProfileLimit
OPTIMIZE_STOP_UNSPECIFIED: OptimizeStop
OPTIMIZE_STOP_STEPS: OptimizeStop
OPTIMIZE_STOP_TIME_BUDGET: OptimizeStop
OPTIMIZE_STOP_CANCELLED: OptimizeStop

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
    __slots__ = ("wheelbase_m", "max_steering_angle_rad", "max_steering_rate_rad_s", "max_lateral_accel_mps2")
    WHEELBASE_M_FIELD_NUMBER: _ClassVar[int]
    MAX_STEERING_ANGLE_RAD_FIELD_NUMBER: _ClassVar[int]
    MAX_STEERING_RATE_RAD_S_FIELD_NUMBER: _ClassVar[int]
    MAX_LATERAL_ACCEL_MPS2_FIELD_NUMBER: _ClassVar[int]
    wheelbase_m: float
    max_steering_angle_rad: float
    max_steering_rate_rad_s: float
    max_lateral_accel_mps2: float
    def __init__(self, wheelbase_m: _Optional[float] = ..., max_steering_angle_rad: _Optional[float] = ..., max_steering_rate_rad_s: _Optional[float] = ..., max_lateral_accel_mps2: _Optional[float] = ...) -> None: ...

class SpeedProfile(_message.Message):
    __slots__ = ("kind", "v0_mps", "vf_mps", "a_max_mps2", "v_max_mps")
    KIND_FIELD_NUMBER: _ClassVar[int]
    V0_MPS_FIELD_NUMBER: _ClassVar[int]
    VF_MPS_FIELD_NUMBER: _ClassVar[int]
    A_MAX_MPS2_FIELD_NUMBER: _ClassVar[int]
    V_MAX_MPS_FIELD_NUMBER: _ClassVar[int]
    kind: SpeedProfileKind
    v0_mps: float
    vf_mps: float
    a_max_mps2: float
    v_max_mps: float
    def __init__(self, kind: _Optional[_Union[SpeedProfileKind, str]] = ..., v0_mps: _Optional[float] = ..., vf_mps: _Optional[float] = ..., a_max_mps2: _Optional[float] = ..., v_max_mps: _Optional[float] = ...) -> None: ...

class GenerateRequest(_message.Message):
    __slots__ = ("goals", "num_samples", "jacobians", "refine_steps", "vehicle", "timeout_ms", "priority", "request_id", "states_encoding", "speed_profile", "goals_float64_le")
    GOALS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    JACOBIANS_FIELD_NUMBER: _ClassVar[int]
    REFINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATES_ENCODING_FIELD_NUMBER: _ClassVar[int]
    SPEED_PROFILE_FIELD_NUMBER: _ClassVar[int]
    GOALS_FLOAT64_LE_FIELD_NUMBER: _ClassVar[int]
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    num_samples: int
    jacobians: bool
    refine_steps: int
    vehicle: Vehicle
    timeout_ms: float
    priority: Priority
    request_id: int
    states_encoding: StatesEncoding
    speed_profile: SpeedProfile
    goals_float64_le: bytes
    def __init__(self, goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., num_samples: _Optional[int] = ..., jacobians: _Optional[bool] = ..., refine_steps: _Optional[int] = ..., vehicle: _Optional[_Union[Vehicle, _Mapping]] = ..., timeout_ms: _Optional[float] = ..., priority: _Optional[_Union[Priority, str]] = ..., request_id: _Optional[int] = ..., states_encoding: _Optional[_Union[StatesEncoding, str]] = ..., speed_profile: _Optional[_Union[SpeedProfile, _Mapping]] = ..., goals_float64_le: _Optional[bytes] = ...) -> None: ...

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

class Controls(_message.Message):
    __slots__ = ("t_s", "v_mps", "a_mps2", "delta_rad", "delta_rate_rad_s")
    T_S_FIELD_NUMBER: _ClassVar[int]
    V_MPS_FIELD_NUMBER: _ClassVar[int]
    A_MPS2_FIELD_NUMBER: _ClassVar[int]
    DELTA_RAD_FIELD_NUMBER: _ClassVar[int]
    DELTA_RATE_RAD_S_FIELD_NUMBER: _ClassVar[int]
    t_s: _containers.RepeatedScalarFieldContainer[float]
    v_mps: _containers.RepeatedScalarFieldContainer[float]
    a_mps2: _containers.RepeatedScalarFieldContainer[float]
    delta_rad: _containers.RepeatedScalarFieldContainer[float]
    delta_rate_rad_s: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, t_s: _Optional[_Iterable[float]] = ..., v_mps: _Optional[_Iterable[float]] = ..., a_mps2: _Optional[_Iterable[float]] = ..., delta_rad: _Optional[_Iterable[float]] = ..., delta_rate_rad_s: _Optional[_Iterable[float]] = ...) -> None: ...

class Jacobians(_message.Message):
    __slots__ = ("params", "states", "controls")
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    params: _containers.RepeatedScalarFieldContainer[float]
    states: _containers.RepeatedScalarFieldContainer[float]
    controls: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, params: _Optional[_Iterable[float]] = ..., states: _Optional[_Iterable[float]] = ..., controls: _Optional[_Iterable[float]] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("params", "states", "endpoint_error", "in_domain", "feasible", "converged", "jacobians", "controls", "profile_feasible", "limit_violated", "violation_arc_length_m")
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    ENDPOINT_ERROR_FIELD_NUMBER: _ClassVar[int]
    IN_DOMAIN_FIELD_NUMBER: _ClassVar[int]
    FEASIBLE_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    JACOBIANS_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    PROFILE_FEASIBLE_FIELD_NUMBER: _ClassVar[int]
    LIMIT_VIOLATED_FIELD_NUMBER: _ClassVar[int]
    VIOLATION_ARC_LENGTH_M_FIELD_NUMBER: _ClassVar[int]
    params: Params
    states: States
    endpoint_error: EndpointError
    in_domain: bool
    feasible: bool
    converged: bool
    jacobians: Jacobians
    controls: Controls
    profile_feasible: bool
    limit_violated: ProfileLimit
    violation_arc_length_m: float
    def __init__(self, params: _Optional[_Union[Params, _Mapping]] = ..., states: _Optional[_Union[States, _Mapping]] = ..., endpoint_error: _Optional[_Union[EndpointError, _Mapping]] = ..., in_domain: _Optional[bool] = ..., feasible: _Optional[bool] = ..., converged: _Optional[bool] = ..., jacobians: _Optional[_Union[Jacobians, _Mapping]] = ..., controls: _Optional[_Union[Controls, _Mapping]] = ..., profile_feasible: _Optional[bool] = ..., limit_violated: _Optional[_Union[ProfileLimit, str]] = ..., violation_arc_length_m: _Optional[float] = ...) -> None: ...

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
    __slots__ = ("model", "trajectories", "timing", "request_id", "states_float32_le", "num_samples", "controls_float32_le")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATES_FLOAT32_LE_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FLOAT32_LE_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    timing: Timing
    request_id: int
    states_float32_le: bytes
    num_samples: int
    controls_float32_le: bytes
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., request_id: _Optional[int] = ..., states_float32_le: _Optional[bytes] = ..., num_samples: _Optional[int] = ..., controls_float32_le: _Optional[bytes] = ...) -> None: ...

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
    __slots__ = ("goals", "num_samples", "state_cotangents", "refine_steps", "timeout_ms", "speed_profile", "vehicle", "control_cotangents")
    GOALS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    STATE_COTANGENTS_FIELD_NUMBER: _ClassVar[int]
    REFINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    SPEED_PROFILE_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_FIELD_NUMBER: _ClassVar[int]
    CONTROL_COTANGENTS_FIELD_NUMBER: _ClassVar[int]
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    num_samples: int
    state_cotangents: _containers.RepeatedScalarFieldContainer[float]
    refine_steps: int
    timeout_ms: float
    speed_profile: SpeedProfile
    vehicle: Vehicle
    control_cotangents: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., num_samples: _Optional[int] = ..., state_cotangents: _Optional[_Iterable[float]] = ..., refine_steps: _Optional[int] = ..., timeout_ms: _Optional[float] = ..., speed_profile: _Optional[_Union[SpeedProfile, _Mapping]] = ..., vehicle: _Optional[_Union[Vehicle, _Mapping]] = ..., control_cotangents: _Optional[_Iterable[float]] = ...) -> None: ...

class ComputeVjpResponse(_message.Message):
    __slots__ = ("model", "goal_gradients")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    GOAL_GRADIENTS_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    goal_gradients: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., goal_gradients: _Optional[_Iterable[float]] = ...) -> None: ...

class Point(_message.Message):
    __slots__ = ("x", "y")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class Circle(_message.Message):
    __slots__ = ("x", "y", "radius")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    radius: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., radius: _Optional[float] = ...) -> None: ...

class TrackingCost(_message.Message):
    __slots__ = ("polyline", "weight")
    POLYLINE_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    polyline: _containers.RepeatedCompositeFieldContainer[Point]
    weight: float
    def __init__(self, polyline: _Optional[_Iterable[_Union[Point, _Mapping]]] = ..., weight: _Optional[float] = ...) -> None: ...

class ObstacleCost(_message.Message):
    __slots__ = ("circles", "margin", "weight")
    CIRCLES_FIELD_NUMBER: _ClassVar[int]
    MARGIN_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    circles: _containers.RepeatedCompositeFieldContainer[Circle]
    margin: float
    weight: float
    def __init__(self, circles: _Optional[_Iterable[_Union[Circle, _Mapping]]] = ..., margin: _Optional[float] = ..., weight: _Optional[float] = ...) -> None: ...

class SmoothnessCost(_message.Message):
    __slots__ = ("curvature_weight", "steering_rate_weight")
    CURVATURE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    STEERING_RATE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    curvature_weight: float
    steering_rate_weight: float
    def __init__(self, curvature_weight: _Optional[float] = ..., steering_rate_weight: _Optional[float] = ...) -> None: ...

class PreferredGoalCost(_message.Message):
    __slots__ = ("x", "y", "theta", "weight")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    THETA_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    theta: float
    weight: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., theta: _Optional[float] = ..., weight: _Optional[float] = ...) -> None: ...

class GoalCost(_message.Message):
    __slots__ = ("tracking", "obstacles", "smoothness", "preferred_goal")
    TRACKING_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_FIELD_NUMBER: _ClassVar[int]
    SMOOTHNESS_FIELD_NUMBER: _ClassVar[int]
    PREFERRED_GOAL_FIELD_NUMBER: _ClassVar[int]
    tracking: TrackingCost
    obstacles: ObstacleCost
    smoothness: SmoothnessCost
    preferred_goal: PreferredGoalCost
    def __init__(self, tracking: _Optional[_Union[TrackingCost, _Mapping]] = ..., obstacles: _Optional[_Union[ObstacleCost, _Mapping]] = ..., smoothness: _Optional[_Union[SmoothnessCost, _Mapping]] = ..., preferred_goal: _Optional[_Union[PreferredGoalCost, _Mapping]] = ...) -> None: ...

class OptimizeGoalsRequest(_message.Message):
    __slots__ = ("goals", "num_samples", "refine_steps", "vehicle", "speed_profile", "cost", "steps", "step_size", "time_budget_ms", "timeout_ms")
    GOALS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    REFINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_FIELD_NUMBER: _ClassVar[int]
    SPEED_PROFILE_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    STEP_SIZE_FIELD_NUMBER: _ClassVar[int]
    TIME_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    num_samples: int
    refine_steps: int
    vehicle: Vehicle
    speed_profile: SpeedProfile
    cost: GoalCost
    steps: int
    step_size: float
    time_budget_ms: float
    timeout_ms: float
    def __init__(self, goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., num_samples: _Optional[int] = ..., refine_steps: _Optional[int] = ..., vehicle: _Optional[_Union[Vehicle, _Mapping]] = ..., speed_profile: _Optional[_Union[SpeedProfile, _Mapping]] = ..., cost: _Optional[_Union[GoalCost, _Mapping]] = ..., steps: _Optional[int] = ..., step_size: _Optional[float] = ..., time_budget_ms: _Optional[float] = ..., timeout_ms: _Optional[float] = ...) -> None: ...

class CostTerms(_message.Message):
    __slots__ = ("tracking", "obstacles", "curvature", "steering_rate", "preferred_goal")
    TRACKING_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_FIELD_NUMBER: _ClassVar[int]
    CURVATURE_FIELD_NUMBER: _ClassVar[int]
    STEERING_RATE_FIELD_NUMBER: _ClassVar[int]
    PREFERRED_GOAL_FIELD_NUMBER: _ClassVar[int]
    tracking: _containers.RepeatedScalarFieldContainer[float]
    obstacles: _containers.RepeatedScalarFieldContainer[float]
    curvature: _containers.RepeatedScalarFieldContainer[float]
    steering_rate: _containers.RepeatedScalarFieldContainer[float]
    preferred_goal: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, tracking: _Optional[_Iterable[float]] = ..., obstacles: _Optional[_Iterable[float]] = ..., curvature: _Optional[_Iterable[float]] = ..., steering_rate: _Optional[_Iterable[float]] = ..., preferred_goal: _Optional[_Iterable[float]] = ...) -> None: ...

class OptimizeGoalsResponse(_message.Message):
    __slots__ = ("model", "goals", "trajectories", "cost_history", "initial_terms", "final_terms", "final_cost", "best_index", "steps", "stopped", "elapsed_ms", "compile_ms", "num_samples")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    GOALS_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    COST_HISTORY_FIELD_NUMBER: _ClassVar[int]
    INITIAL_TERMS_FIELD_NUMBER: _ClassVar[int]
    FINAL_TERMS_FIELD_NUMBER: _ClassVar[int]
    FINAL_COST_FIELD_NUMBER: _ClassVar[int]
    BEST_INDEX_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    STOPPED_FIELD_NUMBER: _ClassVar[int]
    ELAPSED_MS_FIELD_NUMBER: _ClassVar[int]
    COMPILE_MS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    cost_history: _containers.RepeatedScalarFieldContainer[float]
    initial_terms: CostTerms
    final_terms: CostTerms
    final_cost: _containers.RepeatedScalarFieldContainer[float]
    best_index: int
    steps: int
    stopped: OptimizeStop
    elapsed_ms: float
    compile_ms: float
    num_samples: int
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ..., cost_history: _Optional[_Iterable[float]] = ..., initial_terms: _Optional[_Union[CostTerms, _Mapping]] = ..., final_terms: _Optional[_Union[CostTerms, _Mapping]] = ..., final_cost: _Optional[_Iterable[float]] = ..., best_index: _Optional[int] = ..., steps: _Optional[int] = ..., stopped: _Optional[_Union[OptimizeStop, str]] = ..., elapsed_ms: _Optional[float] = ..., compile_ms: _Optional[float] = ..., num_samples: _Optional[int] = ...) -> None: ...
