"""The planner: one compiled function per (bucket, variant) from goals to trajectories.

goals `(B, 5)` float32 -> network (sparse IRBFN) -> optional damped Newton refinement -> sampled
states -> endpoint error, flags -> optional Jacobians with respect to the goal, all inside one
`jax.jit`. Goals outside the trained domain never get the network's extrapolation as a start:
refinement starts them from the exact solver's own initial guess, and `in_domain` says so.
"""

from __future__ import annotations

import functools
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from trajgen.core import solver, spiral
from trajgen.errors import InvalidRequest
from trajgen.limits import (
    BUCKET_SIZES,
    DEFAULT_VEHICLE,
    MAX_COMPILED_VARIANTS,
    MAX_NUM_SAMPLES,
    MAX_REFINE_STEPS,
    SERVING_TOLERANCE,
    VehicleProfile,
)
from trajgen.model import irbfn
from trajgen.model.artifact import bundled_model_dir, load_model
from trajgen.model.predict import model_inputs, predict_params

Array = jax.Array


@dataclass(frozen=True)
class Variant:
    """What a compiled planner function computes besides the params (hashable: a cache key).

    Attributes:
      num_samples: states per trajectory (0 = none, else >= 2).
      jacobians: also return d(params)/d(goal) and d(states)/d(goal).
      refine_steps: damped Newton steps after the network (0 = raw network output).
      vehicle: profile for the feasibility flag.
    """

    num_samples: int = 100
    jacobians: bool = False
    refine_steps: int = 0
    vehicle: VehicleProfile = DEFAULT_VEHICLE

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
    """

    params: np.ndarray
    states: np.ndarray
    endpoint_error: np.ndarray
    in_domain: np.ndarray
    feasible: np.ndarray
    converged: np.ndarray
    jacobian_params: np.ndarray | None = None
    jacobian_states: np.ndarray | None = None


def _goal_params(config: irbfn.IRBFNConfig, weights: irbfn.Params, variant: Variant,
                 goal: Array) -> Array:
    """One goal `(5,)` -> params `(5,)`: the network, then the variant's Newton refinement."""
    params = predict_params(config, weights, goal[None])[0]
    if variant.refine_steps:
        # Beyond the region grid the network's output is no start: use the solver's own guess.
        # (kappa_f does not matter here: refinement meets any kappa_f from the network's start,
        # so the start, and the derivatives, do not jump when kappa_f leaves 0.)
        start = jnp.where(network_covers(config, goal[None])[0], params,
                          solver.params_from(goal, solver.initial_guess(goal)))
        params = solver.params_from(goal, solver.newton_refine(goal, start[jnp.array([1, 2, 4])],
                                                               variant.refine_steps))
    return params


def _trajectory(config: irbfn.IRBFNConfig, weights: irbfn.Params, variant: Variant,
                goal: Array) -> tuple[Array, Array]:
    """One goal `(5,)` -> params `(5,)` and states `(S, 5)` (S = max(num_samples, 2))."""
    params = _goal_params(config, weights, variant, goal)
    return params, spiral.sample_states(params, max(variant.num_samples, 2))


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
    """The jitted `(weights, goals (B, 5) float32) -> dict of arrays` for one variant."""

    def plan(weights: irbfn.Params, goals: Array) -> dict[str, Array]:
        params_of = functools.partial(_goal_params, config, weights, variant)
        num_states = max(variant.num_samples, 2)

        def states_of(params: Array) -> Array:
            return spiral.sample_states(params, num_states)

        out: dict[str, Array] = {}
        if variant.jacobians:
            # Chain rule through the params: d states/d goal = d states/d params . d params/d goal,
            # each factor by forward mode with its primal, cheaper than differentiating the
            # composition as one function (its tangents carry the network and the sampling).
            # (The states' primal below is the same computation as in the jvp: XLA shares it.)
            params, jacobian_params = jax.vmap(value_and_jacobian(params_of))(goals)
            _, by_params = jax.vmap(value_and_jacobian(
                lambda p: states_of(p)[: variant.num_samples, 1:5]))(params)
            out["jacobian_params"] = jacobian_params
            out["jacobian_states"] = jnp.einsum("nsij,njk->nsik", by_params, jacobian_params)
        else:
            params = jax.vmap(params_of)(goals)
        states = jax.vmap(states_of)(params)
        endpoint_error = jnp.abs(states[:, -1, 1:4] - goals[:, :3])
        out.update({
            "params": params,
            "states": states[:, : variant.num_samples],
            "endpoint_error": endpoint_error,
            "in_domain": in_model_domain(config, goals),
            "feasible": jax.vmap(lambda p: spiral.is_feasible(p, variant.vehicle))(params),
            "converged": jnp.max(endpoint_error, axis=1) <= SERVING_TOLERANCE,
        })
        return out

    return jax.jit(plan)


def build_vjp_fn(config: irbfn.IRBFNConfig, variant: Variant):
    """The jitted `(weights, goals (B, 5), cotangents (B, S, 4)) -> (B, 5)` goal gradients.

    For a planning loss L(states), given dL/d(x, y, theta, kappa) at every state, returns
    dL/d(goal) by reverse mode through states, refinement and network: what lets a gradient flow
    from the planning loss to goal selection without shipping full Jacobians.
    """

    def one(weights: irbfn.Params, goal: Array, cotangent: Array) -> Array:
        def states_of(g):
            return _trajectory(config, weights, variant, g)[1][:, 1:5]

        _, pullback = jax.vjp(states_of, goal)
        return pullback(cotangent)[0]

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def _pad_rows(a: np.ndarray, size: int, *, edge: bool) -> np.ndarray:
    """`a: (rows, ...)` padded to `(size, ...)` with copies of its last row (edge) or zeros."""
    pad = size - a.shape[0]
    if pad == 0:
        return a
    filler = np.repeat(a[-1:], pad, 0) if edge else np.zeros((pad, *a.shape[1:]), a.dtype)
    return np.concatenate([a, filler])


def bucket_for(rows: int, buckets: tuple[int, ...] = BUCKET_SIZES) -> int:
    """The smallest bucket holding `rows` (rows must not exceed the largest bucket)."""
    for size in buckets:
        if rows <= size:
            return size
    raise ValueError(f"{rows} rows exceed the largest bucket {buckets[-1]}")


class Planner:
    """Generate trajectories with a trained IRBFN (the in-process API of the service)."""

    def __init__(self, config: irbfn.IRBFNConfig, weights: irbfn.Params, metadata: dict[str, Any],
                 *, buckets: tuple[int, ...] = BUCKET_SIZES, path: Path | None = None) -> None:
        self.config = config
        self.weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), weights)
        self.metadata = metadata
        self.buckets = tuple(sorted(buckets))
        self.path = path
        # Variant or ("vjp", Variant) -> jitted function, least recently used first
        self._fns: OrderedDict[object, Any] = OrderedDict()
        self._warm: set[Variant] = set()  # variants with every bucket compiled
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
        """
        with self._lock:
            if key in self._fns:
                self._fns.move_to_end(key)
            else:
                self._fns[key] = build()
                while len(self._fns) > MAX_COMPILED_VARIANTS:
                    evicted, _ = self._fns.popitem(last=False)
                    self._warm.discard(evicted)
            return self._fns[key]

    def is_warm(self, variant: Variant) -> bool:
        """Every bucket of `variant` is compiled: running it costs no compilation."""
        with self._lock:
            return variant in self._warm and variant in self._fns

    def run_bucket(self, goals: np.ndarray, variant: Variant) -> tuple[dict[str, np.ndarray], int]:
        """Plan up to the largest bucket of float32 goal rows, padded to their bucket.

        Args:
          goals: `(rows, 5)` float32, rows <= max bucket.
        Returns:
          (arrays with leading dim rows, padded rows).
        """
        rows = goals.shape[0]
        size = bucket_for(rows, self.buckets)
        padded = _pad_rows(goals, size, edge=True)
        fn = self._compiled(variant, lambda: build_plan_fn(self.config, variant))
        before = fn._cache_size()
        out = fn(self.weights, jnp.asarray(padded, jnp.float32))
        if fn._cache_size() != before:
            self.compiles += 1
        return {k: np.asarray(v)[:rows] for k, v in out.items()}, size

    def warmup(self, variants: list[Variant] | None = None) -> None:
        """Compile every bucket for each variant (default: the plain default variant).

        Thread-safe, and may run beside `run_bucket` on another thread (the engine compiles a
        new variant on a worker thread while the device thread serves the warm ones).
        """
        for variant in variants or [Variant()]:
            variant.check()
            for size in self.buckets:
                self.run_bucket(np.tile(np.array([[5.0, 0.0, 0.0, 0.0, 0.0]], np.float32), (size, 1)),
                                variant)
            with self._lock:
                if variant in self._fns:
                    self._warm.add(variant)

    def generate(self, goals: object, num_samples: int = 100, jacobians: bool = False,
                 refine_steps: int = 0, vehicle: VehicleProfile | None = None) -> Plan:
        """Trajectories for goals.

        Args:
          goals: `(n, 3..5)` rows (x, y, theta[, kappa0[, kappa_f]]), metres and radians.
          num_samples: states per trajectory (0 = none).
          jacobians: also return Jacobians with respect to the goals.
          refine_steps: Newton steps after the network.
          vehicle: feasibility profile (default F1TENTH).
        Returns:
          `Plan`. Raises InvalidRequest for bad goals or options.
        """
        variant = Variant(num_samples, bool(jacobians), int(refine_steps), vehicle or DEFAULT_VEHICLE)
        variant.check()
        rows = solver.as_goal_array(goals, dtype=np.float32)
        step = self.buckets[-1]
        parts = [self.run_bucket(rows[i:i + step], variant)[0] for i in range(0, len(rows), step)]
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return Plan(**merged)

    def vjp(self, goals: object, state_cotangents: object, *, refine_steps: int = 0) -> np.ndarray:
        """Gradient of a planning loss with respect to the goals.

        Args:
          goals: `(n, 3..5)`.
          state_cotangents: `(n, S, 4)` dL/d(x, y, theta, kappa) at S = num_samples states.
          refine_steps: as in `generate`.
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
        variant = Variant(cot.shape[1], False, int(refine_steps))
        variant.check()
        fn = self._compiled(("vjp", variant), lambda: build_vjp_fn(self.config, variant))
        step = self.buckets[-1]
        out = []
        for i in range(0, len(rows), step):
            g, c = rows[i:i + step], cot[i:i + step]
            size = bucket_for(len(g), self.buckets)
            grads = fn(self.weights, _pad_rows(g, size, edge=True), _pad_rows(c, size, edge=False))
            out.append(np.asarray(grads)[: len(g)])
        return np.concatenate(out)
