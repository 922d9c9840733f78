"""The public methods, once for the sync clients and once for the async ones.

Each method builds an `Operation` in `_core` and runs it with retries over the subclass's
`_once(op, timeout_s)`, which sends one attempt and raises a `TrajgenClientError` on failure.
"""

from __future__ import annotations

import abc
from typing import Any, Self, TypeVar

import numpy as np

from trajgen_client import _core
from trajgen_client._config import DEFAULT_RETRY, DEFAULT_TIMEOUT_S, RetryPolicy
from trajgen_client._types import (
    Cost,
    GenerateResult,
    OptimizeResult,
    Priority,
    SpeedProfile,
    Vehicle,
)

T = TypeVar("T")


class _Common:
    def __init__(self, *, timeout_s: float = DEFAULT_TIMEOUT_S, retry: RetryPolicy = DEFAULT_RETRY,
                 packed_goals: bool = False) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.retry = retry
        self.packed_goals = bool(packed_goals)  # gRPC Generate's goals as one bytes field


class SyncClient(_Common, abc.ABC):
    """generate / vjp / optimize_goals / model / ready, blocking; use as a context manager or
    call close()."""

    def generate(self, goals: np.ndarray | Any, num_samples: int = 100, *,
                 jacobians: bool = False, refine_steps: int = 0, vehicle: Vehicle | None = None,
                 speed_profile: SpeedProfile | None = None, timeout_ms: float | None = None,
                 priority: Priority | None = None) -> GenerateResult:
        """Trajectories for goals, one per goal, in order.

        Args:
          goals: `(n, 3..5)` rows (x, y, theta[, kappa0[, kappa_f]]), metres and radians; numpy
            array or nested sequence; 1 <= n <= 4096.
          num_samples: states per trajectory, 0 or 2..1000.
          jacobians: also return d(params, states)/d(goal).
          refine_steps: damped Newton steps after the network, 0..10.
          vehicle: steering geometry, and the dynamic limits checked along a speed profile
            (None: the server's default, F1TENTH, no dynamic limits).
          speed_profile: with one, the result also has `controls` `(n, num_samples, 5)`,
            `profile_feasible`, `limit_violated`, `violation_arc_length` and, with jacobians,
            `jacobian_controls`.
          timeout_ms: deadline of the whole call, retries included (None: the client's
            timeout_s); sent as the request's timeout_ms and used as the transport timeout.
          priority: "realtime" (the server's default) or "bulk".
        Returns:
          `GenerateResult`; `params` is `(n, 5)`, `states` `(n, num_samples, 5)`.
        Raises:
          TrajgenClientError (a subclass: InvalidRequest names the field).
        """
        return self._run(_core.generate_operation(
            goals, num_samples=num_samples, jacobians=jacobians, refine_steps=refine_steps,
            vehicle=vehicle, speed_profile=speed_profile, timeout_ms=timeout_ms,
            priority=priority, default_timeout_s=self.timeout_s, packed_goals=self.packed_goals))

    def vjp(self, goals: np.ndarray | Any, state_cotangents: np.ndarray | Any, *,
            control_cotangents: np.ndarray | Any | None = None,
            speed_profile: SpeedProfile | None = None, vehicle: Vehicle | None = None,
            refine_steps: int = 0, timeout_ms: float | None = None) -> np.ndarray:
        """Gradient of a loss of the states (and controls) with respect to the goals.

        Args:
          goals: `(n, 3..5)` as in `generate`.
          state_cotangents: `(n, S, 4)` dL/d(x, y, theta, kappa) at the S = num_samples states
            of each goal, S in 2..1000.
          control_cotangents: `(n, S, 5)` dL/d(t, v, a, delta, delta_rate) (needs speed_profile;
            None: zeros).
          speed_profile: the profile the controls follow.
          vehicle: its wheelbase steers the controls.
          refine_steps, timeout_ms: as in `generate`.
        Returns:
          `(n, 5)` float32 dL/d(x, y, theta, kappa0, kappa_f).
        """
        return self._run(_core.vjp_operation(
            goals, state_cotangents, control_cotangents=control_cotangents,
            speed_profile=speed_profile, vehicle=vehicle, refine_steps=refine_steps,
            timeout_ms=timeout_ms, default_timeout_s=self.timeout_s))

    def optimize_goals(self, goals: np.ndarray | Any, cost: Cost, *, steps: int | None = None,
                       step_size: float | None = None, num_samples: int | None = None,
                       refine_steps: int = 0, speed_profile: SpeedProfile | None = None,
                       vehicle: Vehicle | None = None, time_budget_ms: float | None = None,
                       timeout_ms: float | None = None) -> OptimizeResult:
        """Improve candidate goals by gradient (Adam) steps on a cost of their trajectories.

        POST /v1/goals:optimize / OptimizeGoals; see docs/goal-selection.md. None leaves an
        option to the server's default.

        Args:
          goals: `(n, 3..5)` candidates as in `generate`, 1 <= n <= 512; x, y, theta move,
            kappa0 and kappa_f stay.
          cost: the terms and weights (`Cost(tracking=TrackingCost(...), ...)`).
          steps: at most this many gradient steps, 1..200 (None: 20).
          step_size: Adam learning rate, metres or radians per step, (0, 10] (None: 0.05).
          num_samples: states the cost is evaluated on and returned, 2..1000 (None: 32).
          refine_steps, vehicle, speed_profile: as in `generate`.
          time_budget_ms: the server's wall-clock budget for the steps, compilation excluded,
            (0, 30000] (None: 5000); the result so far is returned, `stopped="time_budget"`.
          timeout_ms: as in `generate`; a new shape compiles on first use for seconds on a CPU.
        Returns:
          `OptimizeResult`: improved `goals` `(n, 5)`, their `trajectories`, `cost_history`
          `(steps + 1, n)`, `initial_terms` / `final_terms`, `final_cost`, `best_index`, `stopped`.
        Raises:
          TrajgenClientError (InvalidRequest names the field, e.g. "cost.tracking.weight").
        """
        return self._run(_core.optimize_operation(
            goals, cost, num_samples=num_samples, refine_steps=refine_steps, steps=steps,
            step_size=step_size, time_budget_ms=time_budget_ms, speed_profile=speed_profile,
            vehicle=vehicle, timeout_ms=timeout_ms, default_timeout_s=self.timeout_s))

    def model(self, *, timeout_ms: float | None = None) -> dict[str, Any]:
        """The GET /v1/model document: model ref, trained domain, architecture, accuracy,
        batching and limits."""
        return self._run(_core.model_operation(timeout_ms=timeout_ms,
                                               default_timeout_s=self.timeout_s))

    @abc.abstractmethod
    def ready(self) -> bool:
        """Whether the service is up and warmed up (one probe, never retried, never raises)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the connections."""

    @abc.abstractmethod
    def _once(self, op: _core.Operation[T], timeout_s: float) -> T:
        """One attempt with `timeout_s` left; raises TrajgenClientError."""

    def _run(self, op: _core.Operation[T]) -> T:
        return _core.run_sync(self.retry, op, self._once)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class AsyncClient(_Common, abc.ABC):
    """The methods of `SyncClient`, as coroutines; use `async with` or await close()."""

    async def generate(self, goals: np.ndarray | Any, num_samples: int = 100, *,
                       jacobians: bool = False, refine_steps: int = 0,
                       vehicle: Vehicle | None = None, speed_profile: SpeedProfile | None = None,
                       timeout_ms: float | None = None,
                       priority: Priority | None = None) -> GenerateResult:
        """As `SyncClient.generate`."""
        return await self._run(_core.generate_operation(
            goals, num_samples=num_samples, jacobians=jacobians, refine_steps=refine_steps,
            vehicle=vehicle, speed_profile=speed_profile, timeout_ms=timeout_ms,
            priority=priority, default_timeout_s=self.timeout_s, packed_goals=self.packed_goals))

    async def vjp(self, goals: np.ndarray | Any, state_cotangents: np.ndarray | Any, *,
                  control_cotangents: np.ndarray | Any | None = None,
                  speed_profile: SpeedProfile | None = None, vehicle: Vehicle | None = None,
                  refine_steps: int = 0, timeout_ms: float | None = None) -> np.ndarray:
        """As `SyncClient.vjp`."""
        return await self._run(_core.vjp_operation(
            goals, state_cotangents, control_cotangents=control_cotangents,
            speed_profile=speed_profile, vehicle=vehicle, refine_steps=refine_steps,
            timeout_ms=timeout_ms, default_timeout_s=self.timeout_s))

    async def optimize_goals(self, goals: np.ndarray | Any, cost: Cost, *,
                             steps: int | None = None, step_size: float | None = None,
                             num_samples: int | None = None, refine_steps: int = 0,
                             speed_profile: SpeedProfile | None = None,
                             vehicle: Vehicle | None = None, time_budget_ms: float | None = None,
                             timeout_ms: float | None = None) -> OptimizeResult:
        """As `SyncClient.optimize_goals`."""
        return await self._run(_core.optimize_operation(
            goals, cost, num_samples=num_samples, refine_steps=refine_steps, steps=steps,
            step_size=step_size, time_budget_ms=time_budget_ms, speed_profile=speed_profile,
            vehicle=vehicle, timeout_ms=timeout_ms, default_timeout_s=self.timeout_s))

    async def model(self, *, timeout_ms: float | None = None) -> dict[str, Any]:
        """As `SyncClient.model`."""
        return await self._run(_core.model_operation(timeout_ms=timeout_ms,
                                                     default_timeout_s=self.timeout_s))

    @abc.abstractmethod
    async def ready(self) -> bool:
        """As `SyncClient.ready`."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the connections."""

    @abc.abstractmethod
    async def _once(self, op: _core.Operation[T], timeout_s: float) -> T:
        """One attempt with `timeout_s` left; raises TrajgenClientError."""

    async def _run(self, op: _core.Operation[T]) -> T:
        return await _core.run_async(self.retry, op, self._once)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()
