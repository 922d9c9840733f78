"""Engine results as protobuf messages: the gRPC responses, and REST's `application/x-protobuf`."""

from __future__ import annotations

from typing import Any

import numpy as np

from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb

PROTOBUF_CONTENT_TYPE = "application/x-protobuf"


def model_ref_message(model: dict[str, str]) -> pb.ModelRef:
    """{name, version} -> ModelRef."""
    return pb.ModelRef(name=model["name"], version=model["version"])


def _varint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int."""
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _fixed32_fields(values: np.ndarray) -> np.ndarray:
    """`(n, k)` floats -> `(n, 5 k)` bytes of fields 1..k of wire type fixed32 (a float each)."""
    n, k = values.shape
    out = np.empty((n, k, 5), np.uint8)
    out[:, :, 0] = [(field << 3) | 5 for field in range(1, k + 1)]
    out[:, :, 1:] = np.ascontiguousarray(values, "<f4").view(np.uint8).reshape(n, k, 4)
    return out.reshape(n, 5 * k)


def _length_delimited(field: int, body: np.ndarray) -> np.ndarray:
    """`(n, L)` message bodies -> `(n, L')` bytes of field `field` holding them (wire type 2)."""
    head = np.frombuffer(bytes([(field << 3) | 2]) + _varint(body.shape[1]), np.uint8)
    return np.concatenate([np.broadcast_to(head, (body.shape[0], head.size)), body], axis=1)


def _trajectories_wire(plan: Any, with_states: bool) -> bytes:
    """GenerateResponse.trajectories (field 2) of a plain plan as wire bytes, built with numpy.

    The message-by-message encoder costs about 10 us per trajectory in Python, as much as
    planning it; every Trajectory of a plan without Jacobians or a profile has the same length
    (S fixed per request), so its bytes are columns of one `(n, L)` array. Parsed, they are the
    same message `encode_plan`'s generic path builds (tests/transports check it).
    """
    n = plan.params.shape[0]
    flags = np.stack([plan.in_domain, plan.feasible, plan.converged], axis=1).astype(np.uint8)
    bools = np.empty((n, 3, 2), np.uint8)
    bools[:, :, 0] = [(4 << 3), (5 << 3), (6 << 3)]  # fields 4-6, wire type varint
    bools[:, :, 1] = flags
    parts = [_length_delimited(1, _fixed32_fields(plan.params))]
    if with_states:
        columns = np.ascontiguousarray(plan.states.transpose(0, 2, 1), "<f4")  # (n, 5, S)
        packed = [_length_delimited(k + 1, columns[:, k].view(np.uint8)) for k in range(5)]
        parts.append(_length_delimited(2, np.concatenate(packed, axis=1)))
    parts += [_length_delimited(3, _fixed32_fields(plan.endpoint_error)), bools.reshape(n, 6)]
    return _length_delimited(2, np.concatenate(parts, axis=1)).tobytes()


def encode_plan(plan: Any, timing: Any, model: dict[str, str], request_id: int, *,
                states_bytes: bool = False, generic: bool = False) -> pb.GenerateResponse:
    """Plan arrays -> GenerateResponse: states as packed float32 columns per trajectory, or with
    `states_bytes` as one little-endian float32 `(n, S, 5)` bytes field.

    A plan without Jacobians or a profile is encoded by `_trajectories_wire` (unless `generic`);
    otherwise arrays go in as Python lists (`tolist()` once per array): protobuf iterating numpy
    scalars one by one is about ten times slower.
    """
    n = plan.params.shape[0]
    num_samples = 0 if plan.states is None else plan.states.shape[1]
    has_states = num_samples > 0 and not states_bytes
    with_jacobians = plan.jacobian_params is not None
    with_profile = plan.controls is not None
    response = pb.GenerateResponse(
        model=model_ref_message(model), request_id=request_id,
        timing=pb.Timing(queue_ms=timing.queue_ms, compute_ms=timing.compute_ms,
                         batch_rows=int(timing.batch_rows)), num_samples=num_samples)
    if states_bytes and num_samples:
        response.states_float32_le = np.ascontiguousarray(plan.states, "<f4").tobytes()
        if with_profile:
            response.controls_float32_le = np.ascontiguousarray(plan.controls, "<f4").tobytes()
    if not (generic or with_jacobians or with_profile):
        response.MergeFromString(_trajectories_wire(plan, has_states))
        return response
    states = plan.states.transpose(0, 2, 1).tolist() if has_states else None
    params, errors = plan.params.tolist(), plan.endpoint_error.tolist()
    in_domain, feasible = plan.in_domain.tolist(), plan.feasible.tolist()
    converged = plan.converged.tolist()
    if with_jacobians:
        jp = plan.jacobian_params.reshape(n, -1).tolist()
        js = plan.jacobian_states.reshape(n, -1).tolist()
    if with_profile:
        controls = plan.controls.transpose(0, 2, 1).tolist() if has_states else None
        limit, arc = plan.limit_violated.tolist(), plan.violation_arc_length.tolist()
        profile_ok = plan.profile_feasible.tolist()
        jc = (plan.jacobian_controls.reshape(n, -1).tolist()
              if with_jacobians and plan.jacobian_controls is not None else None)
    for i in range(n):
        p, e = params[i], errors[i]
        t = response.trajectories.add(
            params=pb.Params(kappa0=p[0], kappa1=p[1], kappa2=p[2], kappa3=p[3], arc_length_m=p[4]),
            endpoint_error=pb.EndpointError(x_m=e[0], y_m=e[1], theta_rad=e[2]),
            in_domain=bool(in_domain[i]), feasible=bool(feasible[i]), converged=bool(converged[i]))
        if has_states:
            st = states[i]
            t.states.s_m[:] = st[0]
            t.states.x_m[:] = st[1]
            t.states.y_m[:] = st[2]
            t.states.theta_rad[:] = st[3]
            t.states.kappa_per_m[:] = st[4]
        if with_jacobians:
            t.jacobians.params[:] = jp[i]
            t.jacobians.states[:] = js[i]
        if with_profile:
            t.profile_feasible = bool(profile_ok[i])
            t.limit_violated = limit[i]
            if limit[i]:
                t.violation_arc_length_m = arc[i]
            if controls is not None:
                c = controls[i]
                t.controls.t_s[:] = c[0]
                t.controls.v_mps[:] = c[1]
                t.controls.a_mps2[:] = c[2]
                t.controls.delta_rad[:] = c[3]
                t.controls.delta_rate_rad_s[:] = c[4]
            if jc is not None:
                t.jacobians.controls[:] = jc[i]
    return response


_STOPPED = {"steps": pb.OPTIMIZE_STOP_STEPS, "time_budget": pb.OPTIMIZE_STOP_TIME_BUDGET,
            "cancelled": pb.OPTIMIZE_STOP_CANCELLED}


def _cost_terms(terms: np.ndarray) -> pb.CostTerms:
    """`(n, 5)` in the order of optimize.TERM_NAMES -> CostTerms."""
    cols = np.ascontiguousarray(terms.T).tolist()
    return pb.CostTerms(tracking=cols[0], obstacles=cols[1], curvature=cols[2],
                        steering_rate=cols[3], preferred_goal=cols[4])


def encode_optimize(result: Any, model: dict[str, str]) -> pb.OptimizeGoalsResponse:
    """An optimize.OptimizeResult -> OptimizeGoalsResponse (trajectories as in encode_plan)."""
    plan = encode_plan(result.plan, _NoTiming(), model, 0)
    return pb.OptimizeGoalsResponse(
        model=model_ref_message(model),
        goals=[pb.Goal(x=g[0], y=g[1], theta=g[2], kappa0=g[3], kappa_f=g[4])
               for g in result.goals.tolist()],
        trajectories=plan.trajectories, cost_history=result.cost_history.ravel().tolist(),
        initial_terms=_cost_terms(result.initial_terms),
        final_terms=_cost_terms(result.final_terms), final_cost=result.final_cost.tolist(),
        best_index=int(result.best_index), steps=int(result.steps),
        stopped=_STOPPED[result.stopped], elapsed_ms=result.elapsed_s * 1e3,
        compile_ms=result.compile_s * 1e3, num_samples=plan.num_samples)


class _NoTiming:
    queue_ms = compute_ms = 0.0
    batch_rows = 0
