"""The planner: one compiled function per (bucket, variant) from goals to trajectories.

goals `(B, 5)` float32 -> network (sparse IRBFN) -> optional damped Newton refinement -> sampled
states -> endpoint error, flags -> optional Jacobians with respect to the goal, all inside one
`jax.jit`. Goals outside the trained domain never get the network's extrapolation as a start:
refinement starts them from the exact solver's own initial guess, and `in_domain` says so.
With a speed profile the rows also carry its numbers (`(B, 11)`, `limits.PROFILE_COLUMNS`) and the
function returns the controls and dynamic-limit flags too (`trajgen.core.profile`).
"""

from __future__ import annotations

import functools
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from trajgen import native
from trajgen.core import profile, solver, spiral
from trajgen.engine.controls import SpeedProfile, columns_for, kind_of, widen
from trajgen.errors import InvalidRequest
from trajgen.limits import (
    BUCKET_SIZES,
    DEFAULT_CPU_ASYNC_DISPATCH,
    DEFAULT_KERNELS,
    DEFAULT_NUM_SAMPLES,
    DEFAULT_VEHICLE,
    GOAL_COLUMNS,
    KERNEL_CHOICES,
    PROFILE_COLUMNS,
    MAX_COMPILED_VARIANTS,
    MAX_NUM_SAMPLES,
    MAX_REFINE_STEPS,
    SERVING_TOLERANCE,
    STATE_COLUMNS,
    VehicleProfile,
)
from trajgen.model import irbfn
from trajgen.model.artifact import bundled_model_dir, load_model
from trajgen.model.predict import (
    model_inputs,
    native_unsupported,
    predict_params,
    serving_weights,
)

Array = jax.Array


class Variant(NamedTuple):
    """What a compiled planner function computes besides the params (hashable: a cache key).

    A tuple, so hashing and comparing one run in C: every request looks its variant up several
    times (the planner's caches, the batcher's queues), and a transport builds a new, equal
    Variant for each request.

    Attributes:
      num_samples: states per trajectory (0 = none, else >= 2).
      jacobians: also return d(params)/d(goal) and d(states)/d(goal).
      refine_steps: damped Newton steps after the network (0 = raw network output).
      vehicle: profile for the feasibility flag (and the wheelbase of the steering controls).
      speed_profile: the speed profile's kind (`profile.Kind`; NONE = no controls). Its numbers
        and the dynamic limits are not part of the variant: they travel with the rows.
    """

    num_samples: int = DEFAULT_NUM_SAMPLES
    jacobians: bool = False
    refine_steps: int = 0
    vehicle: VehicleProfile = DEFAULT_VEHICLE
    speed_profile: profile.Kind = profile.Kind.NONE

    @property
    def row_width(self) -> int:
        """Columns of the rows this variant's function takes: the goal, then the profile's."""
        return len(GOAL_COLUMNS) + (len(PROFILE_COLUMNS) if self.speed_profile else 0)

    def check(self) -> None:
        """Raise InvalidRequest naming the field that is out of range."""
        if not (self.num_samples == 0 or 2 <= self.num_samples <= MAX_NUM_SAMPLES):
            raise InvalidRequest(f"num_samples must be 0 or in [2, {MAX_NUM_SAMPLES}], got "
                                 f"{self.num_samples}", field="num_samples")
        if not 0 <= self.refine_steps <= MAX_REFINE_STEPS:
            raise InvalidRequest(f"refine_steps must be in [0, {MAX_REFINE_STEPS}], got "
                                 f"{self.refine_steps}", field="refine_steps")
        v = self.vehicle
        if not (np.isfinite(v.wheelbase_m) and v.wheelbase_m > 0):
            raise InvalidRequest("vehicle.wheelbase must be a positive number", field="vehicle.wheelbase")
        if not (np.isfinite(v.max_steering_angle_rad) and 0 < v.max_steering_angle_rad < np.pi / 2):
            raise InvalidRequest("vehicle.max_steering_angle must be in (0, pi/2)",
                                 field="vehicle.max_steering_angle")
        if self.speed_profile not in set(profile.Kind):
            raise InvalidRequest(f"unknown speed profile kind {self.speed_profile!r}",
                                 field="speed_profile.kind")


class Plan(NamedTuple):
    """Trajectories for n goals (numpy arrays).

    Attributes:
      params: `(n, 5)` kappa0, kappa1, kappa2, kappa3, arc_length.
      states: `(n, S, 5)` s, x, y, theta, kappa at S points from 0 to sf (S = num_samples).
      endpoint_error: `(n, 3)` |endpoint - goal| in x, y (m) and theta (rad).
      in_domain: `(n,)` the goal lies in the model's trained domain (and kappa_f = 0 there).
      feasible: `(n,)` max |kappa| within the vehicle's limit.
      converged: `(n,)` max endpoint_error <= SERVING_TOLERANCE.
      jacobian_params: `(n, 5, 5)` d params / d goal (x, y, theta, kappa0, kappa_f), or None.
      jacobian_states: `(n, S, 4, 5)` d (x, y, theta, kappa) / d goal, or None.
      controls: `(n, S, 5)` t, v, a, delta, delta_rate at the states (speed profile only).
      profile_feasible: `(n,)` no dynamic limit violated (speed profile only).
      limit_violated: `(n,)` int32 `profile.Limit` violated first along the arc length, 0 none.
      violation_arc_length: `(n,)` arc length of that first violation, m; NaN when none.
      jacobian_controls: `(n, S, 5, 5)` d (t, v, a, delta, delta_rate) / d goal (speed profile
        and jacobians only).
    """

    params: np.ndarray
    states: np.ndarray
    endpoint_error: np.ndarray
    in_domain: np.ndarray
    feasible: np.ndarray
    converged: np.ndarray
    jacobian_params: np.ndarray | None = None
    jacobian_states: np.ndarray | None = None
    controls: np.ndarray | None = None
    profile_feasible: np.ndarray | None = None
    limit_violated: np.ndarray | None = None
    violation_arc_length: np.ndarray | None = None
    jacobian_controls: np.ndarray | None = None

    @classmethod
    def of(cls, names: tuple[str, ...], values: tuple[np.ndarray, ...]) -> Plan:
        """The Plan of named arrays, e.g. `run_bucket`'s. (Where the names are Plan's leading
        fields, the engine's batcher builds the Plan itself: `Batcher(values_type=Plan)`.)"""
        return cls(**dict(zip(names, values)))


def _plan_rank(name: str) -> int:
    """Where an output goes in Plan's field order (a name that is not a field: last)."""
    return Plan._fields.index(name) if name in Plan._fields else len(Plan._fields)


def _native_endpoint_and_jacobian(params: Array) -> tuple[Array, Array]:
    """`spiral.endpoint_and_jacobian` from the native sampler (its 2-state quadrature; values
    only, not differentiable): params `(5,)` -> endpoint `(3,)`, jacobian `(3, 5)`."""
    states, jac = native.sample_states_and_jacobian(params, 2)
    return states[-1, 1:4], jac[-1, :3]


def _goal_params(config: irbfn.IRBFNConfig, weights: irbfn.Params, variant: Variant,
                 goal: Array, *, differentiable: bool = True) -> Array:
    """One goal `(5,)` -> params `(5,)`: the network, then the variant's Newton refinement.

    differentiable=False lets the refinement evaluate the endpoint with the native kernel (when
    the weights are native), which has no derivatives of its own.
    """
    params = predict_params(config, weights, goal[None])[0]
    if variant.refine_steps:
        # Beyond the region grid the network's output is no start: use the solver's own guess.
        # (kappa_f does not matter here: refinement meets any kappa_f from the network's start,
        # so the start, and the derivatives, do not jump when kappa_f leaves 0.)
        start = jnp.where(network_covers(config, goal[None])[0], params,
                          solver.params_from(goal, solver.initial_guess(goal)))
        endpoint = (None if differentiable or not uses_native(weights)
                    else _native_endpoint_and_jacobian)
        params = solver.params_from(goal, solver.newton_refine(
            goal, start[jnp.array([1, 2, 4])], variant.refine_steps,
            endpoint_and_jacobian=endpoint))
    return params


def uses_native(weights: irbfn.Params | native.NetTables) -> bool:
    """Whether these serving weights run on the native kernels (`serving_weights`): then the
    states are sampled by the native kernel too."""
    return isinstance(weights, native.NetTables)


def states_fn(weights: irbfn.Params | native.NetTables):
    """`(params (..., 5), num_samples) -> (..., S, 5)`: the sampler that goes with the weights."""
    if uses_native(weights):
        return native.sample_states
    return lambda params, num: jnp.vectorize(lambda p: spiral.sample_states(p, num),
                                             signature="(5)->(s,5)")(params)


def _trajectory(config: irbfn.IRBFNConfig, weights: irbfn.Params, variant: Variant,
                goal: Array) -> tuple[Array, Array]:
    """One goal `(5,)` -> params `(5,)` and states `(S, 5)` (S = max(num_samples, 2))."""
    params = _goal_params(config, weights, variant, goal)
    return params, states_fn(weights)(params, max(variant.num_samples, 2))


def controls_fn(variant: Variant):
    """`(params (5,), profile row (6,)) -> (S, 5)` controls at the variant's S states (S >= 2)."""
    kind, wheelbase = profile.Kind(variant.speed_profile), variant.vehicle.wheelbase_m
    num_states = max(variant.num_samples, 2)

    def controls(params: Array, row: Array) -> Array:
        return profile.sample_controls(params, profile.inputs_from(row), num_states, kind=kind,
                                       wheelbase=wheelbase)

    return controls


def _profile_outputs(variant: Variant, params: Array, profile_rows: Array,
                     jacobian_params: Array | None) -> dict[str, Array]:
    """Controls, limit checks and (with jacobian_params) d controls / d goal of a batch."""
    controls_of = controls_fn(variant)
    kind, wheelbase = profile.Kind(variant.speed_profile), variant.vehicle.wheelbase_m
    s = variant.num_samples
    check = jax.vmap(lambda p, q: profile.check_limits(p, profile.inputs_from(q), kind=kind,
                                                       wheelbase=wheelbase))(params, profile_rows)
    out = {"controls": jax.vmap(controls_of)(params, profile_rows)[:, :s],
           "profile_feasible": check.feasible, "limit_violated": check.limit,
           "violation_arc_length": check.arc_length}
    if jacobian_params is not None:
        # The controls depend on the goal through the params only (the row's numbers are fixed).
        _, by_params = jax.vmap(lambda p, q: value_and_jacobian(
            lambda pp: controls_of(pp, q)[:s])(p))(params, profile_rows)
        out["jacobian_controls"] = chain_jacobians(by_params, jacobian_params)
    return out


def chain_jacobians(outer: Array, inner: Array) -> Array:
    """The chain rule per row: `outer (n, S, i, j)` times `inner (n, j, k)` -> `(n, S, i, k)`.

    Written as j broadcast products summed, not as an einsum: XLA:CPU turns the einsum into n tiny
    batched matrix products, about 7x slower for (512, 100, 4, 5) x (512, 5, 5).
    """
    return sum(outer[..., j, None] * inner[:, None, None, j, :] for j in range(outer.shape[-1]))


def value_and_jacobian(fn):
    """`x (D,) -> (fn(x), d fn / d x)` by forward mode, the primal computed once.

    One `jvp` per input direction, vmapped over the directions: the primal does not depend on
    the direction, so it is evaluated once (unlike `jax.jacfwd` followed by a separate call).
    The Jacobian's input axis is last: `fn(x)` of shape `(...)` gives `(..., D)`.
    """

    def both(x: Array):
        basis = jnp.eye(x.shape[-1], dtype=x.dtype)
        return jax.vmap(lambda t: jax.jvp(fn, (x,), (t,)), out_axes=(None, -1))(basis)

    return both


def network_covers(config: irbfn.IRBFNConfig, goals: Array) -> Array:
    """`(n, 5)` -> `(n,)`: inside the region grid (the domain plus its extra cells) in the split
    inputs and inside the domain in the others, where the network's output is a sound start."""
    inputs = model_inputs(config, goals)
    low, high = np.array(config.domain_low), np.array(config.domain_high)
    for j, dim in enumerate(config.split_dims):
        low[dim], high[dim] = config.region_low[j], config.region_high[j]
    return jnp.all((inputs >= low) & (inputs <= high), axis=-1)


def in_model_domain(config: irbfn.IRBFNConfig, goals: Array) -> Array:
    """`(n, 5)` -> `(n,)`: inside the network's trained domain, with kappa_f = 0 when not an input."""
    inside = irbfn.in_domain(config, model_inputs(config, goals))
    if "kappa_f" not in config.input_names:
        inside &= goals[:, 4] == 0
    return inside


def build_plan_fn(config: irbfn.IRBFNConfig, variant: Variant):
    """The jitted `(weights, rows (B, variant.row_width) float32) -> dict of arrays`.

    Rows are goals `(B, 5)`, followed with a speed profile by its per-row numbers `(B, 6)`.
    """
    return jax.jit(_plan_function(config, variant))


def _plan_function(config: irbfn.IRBFNConfig, variant: Variant):
    """`build_plan_fn`'s function, not jitted."""
    width = len(GOAL_COLUMNS)

    def plan(weights: irbfn.Params, rows: Array) -> dict[str, Array]:
        goals = rows[:, :width]
        params_of = functools.partial(_goal_params, config, weights, variant)
        num_states = max(variant.num_samples, 2)
        states_of = states_fn(weights)

        out: dict[str, Array] = {}
        checks = None  # (endpoint_error, feasible, converged) where a kernel computed them
        if variant.jacobians:
            # Chain rule through the params: d states/d goal = d states/d params . d params/d goal,
            # each factor by forward mode with its primal, cheaper than differentiating the
            # composition as one function (its tangents carry the network and the sampling).
            params, jacobian_params = jax.vmap(value_and_jacobian(params_of))(goals)
            if uses_native(weights):  # the states and d states / d goal from one kernel call
                states, by_goal = native.sample_states_and_jacobian(params, num_states,
                                                                    chain=jacobian_params)
            else:  # (the states' primal is the same computation as in the jvp: XLA shares it)
                _, by_params = jax.vmap(value_and_jacobian(
                    lambda p: states_of(p, num_states)[:, 1:5]))(params)
                states = states_of(params, num_states)
                by_goal = chain_jacobians(by_params, jacobian_params)
            out["jacobian_params"] = jacobian_params
            out["jacobian_states"] = by_goal[:, : variant.num_samples]
        else:
            params = jax.vmap(functools.partial(params_of, differentiable=False))(goals)
            if uses_native(weights):
                # The states and checks from one kernel call: on the CPU every XLA operation is
                # a step of its own, and the four checks cost more than the kernel's work.
                states, *checks = native.plan_checks(
                    params, goals, spiral.curvature_limit(variant.vehicle, params.dtype),
                    num_states, SERVING_TOLERANCE)
            else:
                states = states_of(params, num_states)
        if checks is None:
            endpoint_error = jnp.abs(states[:, -1, 1:4] - goals[:, :3])
            checks = (endpoint_error,
                      jax.vmap(lambda p: spiral.is_feasible(p, variant.vehicle))(params),
                      jnp.max(endpoint_error, axis=1) <= SERVING_TOLERANCE)
        endpoint_error, feasible, converged = checks
        if variant.num_samples:  # else run_bucket adds empty states: an output costs ~5 us a call
            out["states"] = states[:, : variant.num_samples]
        out.update({
            "params": params,
            "endpoint_error": endpoint_error,
            "in_domain": in_model_domain(config, goals),
            "feasible": feasible,
            "converged": converged,
        })
        if variant.speed_profile:
            out.update(_profile_outputs(variant, params, rows[:, width:],
                                        out.get("jacobian_params")))
        return out

    return plan


# Every output of a jitted function costs a CPU call a few microseconds (its buffer, its Array,
# its copy to numpy): more than the work of the small ones. Outputs with at most this many values
# a row leave `build_packed_plan_fn`'s function packed, one array per dtype.
PACKED_MAX_ROW_VALUES = 16


class _Cut(NamedTuple):
    """Where `Planner.run_bucket` finds one output of a packed plan function.

    Attributes:
      name: the output's name (a Plan field).
      array: the index of its array among the function's outputs; -1 for the states of a
        variant without them (`(n, 0, 5)`, made by run_bucket: an output costs more).
      columns: None (the whole array), an int (one column of a packed array: an output of one
        value a row) or a slice (its columns).
      row_shape: the shape of one row of the output, or None where the columns already have it.
    """

    name: str
    array: int
    columns: int | slice | None
    row_shape: tuple[int, ...] | None


def build_packed_plan_fn(config: irbfn.IRBFNConfig, variant: Variant,
                         weights: irbfn.Params | native.NetTables):
    """`build_plan_fn`'s function with its small outputs packed, what `Planner.run_bucket` runs.

    The outputs with at most PACKED_MAX_ROW_VALUES values a row (params, endpoint_error, the
    flags, ...) are concatenated per dtype into `(B, columns)` arrays; the others (states,
    Jacobians, controls) are returned as they are.

    Args:
      weights: the serving weights, of which only the shapes are read.
    Returns:
      the jitted `(weights, rows (B, variant.row_width)) -> tuple of arrays`, and the `_Cut` of
      every output in Plan's field order (with the empty states of a variant without them).
    """
    plan = _plan_function(config, variant)
    shapes = jax.eval_shape(plan, weights,
                            jax.ShapeDtypeStruct((1, variant.row_width), jnp.float32))
    names = sorted(shapes, key=_plan_rank)
    groups: list[list[str]] = []  # the names of each returned array
    packed_of: dict[Any, list[str]] = {}  # dtype -> its small outputs
    for name in names:
        shape = shapes[name]
        if int(np.prod(shape.shape[1:])) > PACKED_MAX_ROW_VALUES:
            groups.append([name])
        elif shape.dtype in packed_of:
            packed_of[shape.dtype].append(name)
        else:
            packed_of[shape.dtype] = [name]
            groups.append(packed_of[shape.dtype])
    cuts = [] if variant.num_samples else [_Cut("states", -1, None, (0, len(STATE_COLUMNS)))]
    for index, members in enumerate(groups):
        start = 0
        for name in members:
            row_shape = shapes[name].shape[1:]
            size = int(np.prod(row_shape))
            if len(members) == 1:
                cuts.append(_Cut(name, index, None, None))
            elif not row_shape:
                cuts.append(_Cut(name, index, start, None))
            else:
                cuts.append(_Cut(name, index, slice(start, start + size),
                                 None if len(row_shape) == 1 else row_shape))
            start += size

    def packed(weights: irbfn.Params, rows: Array) -> tuple[Array, ...]:
        out = plan(weights, rows)
        return tuple(out[members[0]] if len(members) == 1 else
                     jnp.concatenate([out[k].reshape(rows.shape[0], -1) for k in members], axis=1)
                     for members in groups)

    return jax.jit(packed), tuple(sorted(cuts, key=lambda cut: _plan_rank(cut.name)))


def build_vjp_fn(config: irbfn.IRBFNConfig, variant: Variant):
    """The jitted `(weights, goals (B, 5), cotangents (B, S, 4)) -> (B, 5)` goal gradients.

    For a planning loss L(states), given dL/d(x, y, theta, kappa) at every state, returns
    dL/d(goal) by reverse mode through states, refinement and network: what lets a gradient flow
    from the planning loss to goal selection without shipping full Jacobians.

    With a speed profile the function is `(weights, rows (B, 11), cotangents (B, S, 4),
    control_cotangents (B, S, 5)) -> (B, 5)`: the loss may depend on the controls too.
    """
    if variant.speed_profile:
        controls_of = controls_fn(variant)
        width = len(GOAL_COLUMNS)

        def with_controls(weights: irbfn.Params, row: Array, cotangent: Array,
                          control_cotangent: Array) -> Array:
            def outputs_of(g):
                params, states = _trajectory(config, weights, variant, g)
                return states[:, 1:5], controls_of(params, row[width:])

            _, pullback = jax.vjp(outputs_of, row[:width])
            return pullback((cotangent, control_cotangent))[0]

        return jax.jit(jax.vmap(with_controls, in_axes=(None, 0, 0, 0)))

    def one(weights: irbfn.Params, goal: Array, cotangent: Array) -> Array:
        def states_of(g):
            return _trajectory(config, weights, variant, g)[1][:, 1:5]

        _, pullback = jax.vjp(states_of, goal)
        return pullback(cotangent)[0]

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


# Profile columns of the warm-up rows: valid for every kind (unused numbers are ignored).
_WARMUP_PROFILE_ROW = np.array([1.0, 1.0, 1.0, 1.0, np.inf, np.inf])


def _pad_rows(a: np.ndarray, size: int, *, edge: bool) -> np.ndarray:
    """`a: (rows, ...)` padded to `(size, ...)` with copies of its last row (edge) or zeros."""
    rows = a.shape[0]
    if rows == size:
        return a
    # One allocation and two copies: 1.6 us for 500 goal rows, where np.repeat + np.concatenate
    # took 3.6 us (it runs for every batch).
    out = np.empty((size, *a.shape[1:]), a.dtype)
    out[:rows] = a
    out[rows:] = a[-1] if edge else 0
    return out


def bucket_for(rows: int, buckets: tuple[int, ...] = BUCKET_SIZES) -> int:
    """The smallest bucket holding `rows` (rows must not exceed the largest bucket)."""
    for size in buckets:
        if rows <= size:
            return size
    raise ValueError(f"{rows} rows exceed the largest bucket {buckets[-1]}")


def set_cpu_async_dispatch(enabled: bool = DEFAULT_CPU_ASYNC_DISPATCH) -> bool:
    """Turn JAX's asynchronous dispatch on the CPU backend on or off, for the whole process.

    JAX reads the option once, when its CPU backend starts: call this before the first JAX
    array or computation (`trajgen serve` does, from `Settings.cpu_async_dispatch`). Off, a
    planner call runs on the calling thread instead of being handed to JAX's worker thread
    and waited for; `run_bucket` waits for its results in any case.

    Returns:
      Whether the option is in effect: False when the backend had already started with the
      other value (the call then changes nothing).
    """
    from jax._src import xla_bridge  # backends_are_initialized has no public name

    if xla_bridge.backends_are_initialized():
        return bool(jax.config.read("jax_cpu_enable_async_dispatch")) == enabled
    jax.config.update("jax_cpu_enable_async_dispatch", enabled)
    return True


class Planner:
    """Generate trajectories with a trained IRBFN (the in-process API of the service)."""

    def __init__(self, config: irbfn.IRBFNConfig, weights: irbfn.Params, metadata: dict[str, Any],
                 *, buckets: tuple[int, ...] = BUCKET_SIZES, path: Path | None = None,
                 kernels: str = DEFAULT_KERNELS) -> None:
        """Args: kernels, one of `limits.KERNEL_CHOICES` (see there). Raises ValueError for
        "native" where the kernels are unavailable (not built, another backend, a shared head)."""
        if kernels not in KERNEL_CHOICES:
            raise ValueError(f"kernels must be one of {KERNEL_CHOICES}, got {kernels!r}")
        self.config = config
        self.weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), weights)
        why_not = native.unavailable_reason()
        if why_not is None and jax.default_backend() != "cpu":
            why_not = f"they are CPU kernels and the backend is {jax.default_backend()}"
        if why_not is None:
            why_not = native_unsupported(config)
        if kernels == "native" and why_not is not None:
            raise ValueError(f"kernels='native', but the native kernels are unavailable: {why_not}")
        self.native = kernels != "jax" and why_not is None
        # What the compiled functions take: the params dict, or the native kernel's tables.
        self.serving_weights = serving_weights(config, self.weights, use_native=self.native)
        self.metadata = metadata
        self.buckets = tuple(sorted(buckets))
        self.path = path
        # least recently used first: Variant -> (packed jitted function, its cuts), as
        # build_packed_plan_fn returns them; ("vjp", Variant) -> jitted function
        self._fns: OrderedDict[object, Any] = OrderedDict()
        self._warm: set[tuple[Variant, int]] = set()  # (variant, bucket) pairs compiled
        self._warm_everywhere: frozenset[Variant] = frozenset()  # variants warm in every bucket
        self._lock = threading.Lock()
        self.compiles = 0  # how many (bucket, variant) shapes were compiled; tests check it

    @classmethod
    def load(cls, path: str | Path | None = None, **kwargs: Any) -> Planner:
        """Load the bundled model (path None) or a model directory. Raises ModelFileError."""
        directory = Path(path) if path is not None else bundled_model_dir()
        config, weights, metadata = load_model(directory)
        return cls(config, weights, metadata, path=directory, **kwargs)

    def _compiled(self, key: object, build) -> Any:
        """The jitted function cached under `key`, built by `build()` on first use (thread-safe).

        At most MAX_COMPILED_VARIANTS functions are kept; the least recently used goes first.
        `build()` runs outside the lock: a packed plan function traces its variant to lay out its
        outputs (`build_packed_plan_fn`: 0.2 s with Jacobians, 0.6 s with refinement too), which
        under the lock would hold up every other thread's call, the device thread's warm variants
        included. Two threads may then build one key; the first one stored is kept.
        """
        with self._lock:
            if key in self._fns:
                self._fns.move_to_end(key)
                return self._fns[key]
        built = build()
        with self._lock:
            if key in self._fns:
                self._fns.move_to_end(key)
            else:
                self._fns[key] = built
                while len(self._fns) > MAX_COMPILED_VARIANTS:
                    evicted, _ = self._fns.popitem(last=False)
                    self._warm = {pair for pair in self._warm if pair[0] != evicted}
                    self._warm_everywhere = self._warm_everywhere - {evicted}
            return self._fns[key]

    def _build(self, variant: Variant):
        """The packed plan function of variant and its cuts (`build_packed_plan_fn`)."""
        return build_packed_plan_fn(self.config, variant, self.serving_weights)

    def bucket_of(self, rows: int) -> int:
        """The bucket a batch of `rows` rows runs in (more than the largest are split into it)."""
        return bucket_for(min(rows, self.buckets[-1]), self.buckets)

    def _sizes(self, rows: int | None) -> tuple[int, ...]:
        """Every bucket (rows None) or the one bucket a batch of `rows` rows runs in."""
        return self.buckets if rows is None else (self.bucket_of(rows),)

    def is_warm(self, variant: Variant, rows: int | None = None) -> bool:
        """Running `variant` costs no compilation: for every bucket, or for `rows` rows.

        No lock: it runs for every request, and `_warm` and `_warm_everywhere` are only ever
        replaced or added to.
        """
        if rows is None:
            return variant in self._warm_everywhere and variant in self._fns
        return variant in self._fns and (variant, self.bucket_of(rows)) in self._warm

    def run_bucket(self, rows: np.ndarray, variant: Variant) -> tuple[dict[str, np.ndarray], int]:
        """Plan up to the largest bucket of float32 rows, padded to their bucket.

        Args:
          rows: `(n, variant.row_width)` float32 (goals, then the profile's numbers), n <= max
            bucket.
        Returns:
          (arrays with leading dim n, in Plan's field order; padded rows).
        """
        if rows.ndim != 2 or rows.shape[1] != variant.row_width:
            raise ValueError(f"rows must have shape (n, {variant.row_width}) for this variant, "
                             f"got {rows.shape}")
        n = rows.shape[0]
        size = bucket_for(n, self.buckets)
        padded = _pad_rows(rows, size, edge=True)
        fn, cuts = self._compiled(variant, lambda: self._build(variant))
        before = fn._cache_size()
        # numpy in: jit puts it on the device faster than a jnp.asarray first would (~0.15 ms).
        arrays = [np.asarray(a) for a in fn(self.serving_weights,
                                            np.ascontiguousarray(padded, np.float32))]
        if fn._cache_size() != before:
            self.compiles += 1
        # In Plan's field order (the cuts'), which lets the engine's batcher build the Plan.
        out = {}
        for name, index, columns, row_shape in cuts:
            if index < 0:
                out[name] = np.empty((n, *row_shape), np.float32)
                continue
            a = arrays[index][:n] if columns is None else arrays[index][:n, columns]
            out[name] = a if row_shape is None else a.reshape(n, *row_shape)
        return out, size

    def warmup(self, variants: list[Variant] | None = None, *, rows: int | None = None) -> None:
        """Compile each variant (default: the plain default variant) for every bucket, or only
        for the bucket of `rows` rows; buckets already compiled are skipped.

        Thread-safe, and may run beside `run_bucket` on another thread (the engine compiles a
        new variant on a worker thread while the device thread serves the warm ones).
        """
        for variant in variants or [Variant()]:
            variant.check()
            row = np.concatenate([[5.0, 0.0, 0.0, 0.0, 0.0],
                                  _WARMUP_PROFILE_ROW if variant.speed_profile else []])
            self._compiled(variant, lambda: self._build(variant))  # a use (LRU)
            for size in self._sizes(rows):
                if self.is_warm(variant, size):
                    continue
                self.run_bucket(np.tile(row.astype(np.float32)[None], (size, 1)), variant)
                with self._lock:
                    if variant in self._fns:
                        self._warm.add((variant, size))
            with self._lock:
                if variant in self._fns and all((variant, b) in self._warm for b in self.buckets):
                    self._warm_everywhere = self._warm_everywhere | {variant}

    def generate(self, goals: object, num_samples: int = DEFAULT_NUM_SAMPLES, jacobians: bool = False,
                 refine_steps: int = 0, vehicle: VehicleProfile | None = None, *,
                 speed_profile: SpeedProfile | None = None,
                 max_steering_rate: float | None = None,
                 max_lateral_accel: float | None = None) -> Plan:
        """Trajectories for goals.

        Args:
          goals: `(n, 3..5)` rows (x, y, theta[, kappa0[, kappa_f]]), metres and radians.
          num_samples: states per trajectory (0 = none).
          jacobians: also return Jacobians with respect to the goals.
          refine_steps: Newton steps after the network.
          vehicle: feasibility profile (default F1TENTH); its wheelbase steers the controls.
          speed_profile: with one, the plan also has `controls` (t, v, a, delta, delta_rate at
            each state), the dynamic-limit flags and, with jacobians, `jacobian_controls`.
          max_steering_rate: rad/s limit on |d delta / dt| (needs speed_profile; None: none).
          max_lateral_accel: m/s^2 limit on v^2 |kappa| (needs speed_profile; None: none).
        Returns:
          `Plan`. Raises InvalidRequest for bad goals or options.
        """
        columns = columns_for(speed_profile, max_steering_rate=max_steering_rate,
                              max_lateral_accel=max_lateral_accel)
        variant = Variant(num_samples, bool(jacobians), int(refine_steps),
                          vehicle or DEFAULT_VEHICLE, kind_of(speed_profile))
        variant.check()
        rows = widen(solver.as_goal_array(goals, dtype=np.float32), columns)
        step = self.buckets[-1]
        parts = [self.run_bucket(rows[i:i + step], variant)[0] for i in range(0, len(rows), step)]
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return Plan(**merged)

    def vjp(self, goals: object, state_cotangents: object, *, refine_steps: int = 0,
            control_cotangents: object | None = None, speed_profile: SpeedProfile | None = None,
            vehicle: VehicleProfile | None = None) -> np.ndarray:
        """Gradient of a planning loss with respect to the goals.

        Args:
          goals: `(n, 3..5)`.
          state_cotangents: `(n, S, 4)` dL/d(x, y, theta, kappa) at S = num_samples states.
          refine_steps: as in `generate`.
          control_cotangents: `(n, S, 5)` dL/d(t, v, a, delta, delta_rate) at the same states
            (needs speed_profile; default zeros).
          speed_profile: the profile the controls follow.
          vehicle: its wheelbase steers the controls (default F1TENTH).
        Returns:
          `(n, 5)` dL/d(x, y, theta, kappa0, kappa_f).
        """
        rows = solver.as_goal_array(goals, dtype=np.float32)
        cot = np.asarray(state_cotangents, dtype=np.float32)
        if cot.ndim != 3 or cot.shape[0] != rows.shape[0] or cot.shape[2] != 4:
            raise InvalidRequest(f"state_cotangents must have shape (n, num_samples, 4) with n = "
                                 f"{rows.shape[0]}, got {cot.shape}", field="state_cotangents")
        if not np.isfinite(cot).all():
            raise InvalidRequest("state_cotangents must be finite", field="state_cotangents")
        if control_cotangents is not None and speed_profile is None:
            raise InvalidRequest("control_cotangents need a speed_profile",
                                 field="control_cotangents")
        columns = columns_for(speed_profile)
        variant = Variant(cot.shape[1], False, int(refine_steps), vehicle or DEFAULT_VEHICLE,
                          kind_of(speed_profile))
        variant.check()
        args = [widen(rows, columns), cot]
        if columns is not None:
            ccot = (np.zeros((*cot.shape[:2], 5), np.float32) if control_cotangents is None
                    else np.asarray(control_cotangents, dtype=np.float32))
            if ccot.shape != (*cot.shape[:2], 5):
                raise InvalidRequest(f"control_cotangents must have shape (n, num_samples, 5) = "
                                     f"{(*cot.shape[:2], 5)}, got {ccot.shape}",
                                     field="control_cotangents")
            if not np.isfinite(ccot).all():
                raise InvalidRequest("control_cotangents must be finite",
                                     field="control_cotangents")
            args.append(ccot)
        fn = self._compiled(("vjp", variant), lambda: build_vjp_fn(self.config, variant))
        step = self.buckets[-1]
        out = []
        for i in range(0, len(rows), step):
            size = bucket_for(min(step, len(rows) - i), self.buckets)
            chunk = [_pad_rows(a[i:i + step], size, edge=k == 0) for k, a in enumerate(args)]
            grads = fn(self.serving_weights, *chunk)
            out.append(np.asarray(grads)[: min(step, len(rows) - i)])
        return np.concatenate(out)
