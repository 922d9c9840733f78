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


class _Row:
    """Fills one buffer of `(n, L)` uint8 rows, column block by column block, with the wire bytes
    of n messages of the same length (each a column of per-message values between constant
    bytes)."""

    def __init__(self, n: int, length: int) -> None:
        self.whole = np.empty(n * length, np.uint8)
        self.buffer = self.whole.reshape(n, length)
        self.at = 0

    def constant(self, data: bytes) -> None:
        self.buffer[:, self.at:self.at + len(data)] = np.frombuffer(data, np.uint8)
        self.at += len(data)

    def column(self, values: np.ndarray) -> None:
        """`(n, w)` uint8 per-message bytes."""
        self.buffer[:, self.at:self.at + values.shape[1]] = values
        self.at += values.shape[1]

    def floats(self, values: np.ndarray) -> None:
        """`(n, w)` float32 per-message values, little-endian, written straight from `values`
        (any strides)."""
        width = 4 * values.shape[1]
        self.buffer[:, self.at:self.at + width].view("<f4")[...] = values
        self.at += width

    def fixed32_fields(self, values: np.ndarray) -> None:
        """`(n, k)` floats as fields 1..k of wire type fixed32 (a float each)."""
        floats = np.ascontiguousarray(values, "<f4").view(np.uint8).reshape(len(values), -1, 4)
        for field in range(1, floats.shape[1] + 1):
            self.constant(bytes([(field << 3) | 5]))
            self.column(floats[:, field - 1])


def _tag(field: int, length: int) -> bytes:
    """Key and length of a length-delimited field (wire type 2)."""
    return bytes([(field << 3) | 2]) + _varint(length)


def _trajectories_wire(plan: Any, with_states: bool) -> np.ndarray:
    """GenerateResponse.trajectories (field 2) of a plain plan as wire bytes, built with numpy.

    The message-by-message encoder costs about 10 us per trajectory in Python, as much as
    planning it; every Trajectory of a plan without Jacobians or a profile has the same length
    (S fixed per request), so its bytes are columns of one `(n, L)` array. Parsed, they are the
    same message `encode_plan`'s generic path builds (tests/transports check it).

    Returns:
      the bytes as a flat uint8 array (not copied into a bytes object: `serialize_plan` joins it).
    """
    n = plan.params.shape[0]
    samples = plan.states.shape[1] if with_states else 0
    column_field = 4 * samples  # one packed float column of the states
    states_body = 5 * (len(_tag(1, column_field)) + column_field)
    body = (2 + 25) + (2 + 15) + 6  # params, endpoint_error, three bools
    if with_states:
        body += len(_tag(2, states_body)) + states_body
    head = _tag(2, body)
    row = _Row(n, len(head) + body)
    row.constant(head)
    row.constant(_tag(1, 25))
    row.fixed32_fields(plan.params)
    if with_states:
        row.constant(_tag(2, states_body))
        for k in range(5):  # the states' columns s, x, y, theta, kappa, each packed
            row.constant(_tag(k + 1, column_field))
            row.floats(plan.states[:, :, k])
    row.constant(_tag(3, 15))
    row.fixed32_fields(plan.endpoint_error)
    flags = np.stack([plan.in_domain, plan.feasible, plan.converged], axis=1).astype(np.uint8)
    for i, field in enumerate((4, 5, 6)):  # varint bools
        row.constant(bytes([field << 3]))
        row.column(flags[:, i:i + 1])
    assert row.at == row.buffer.shape[1]
    return row.whole


def _response_head(plan: Any, timing: Any, model: dict[str, str], request_id: int,
                   states_bytes: bool) -> pb.GenerateResponse:
    """Every GenerateResponse field but the trajectories."""
    num_samples = 0 if plan.states is None else plan.states.shape[1]
    response = pb.GenerateResponse(
        model=model_ref_message(model), request_id=request_id,
        timing=pb.Timing(queue_ms=timing.queue_ms, compute_ms=timing.compute_ms,
                         batch_rows=int(timing.batch_rows)), num_samples=num_samples)
    if states_bytes and num_samples:
        response.states_float32_le = np.ascontiguousarray(plan.states, "<f4").tobytes()
        if plan.controls is not None:
            response.controls_float32_le = np.ascontiguousarray(plan.controls, "<f4").tobytes()
    return response


def _is_plain(plan: Any) -> bool:
    """No Jacobians and no profile: every Trajectory has the same length (`_trajectories_wire`)."""
    return plan.jacobian_params is None and plan.controls is None


# GenerateResponse.states_float32_le, which serialize_plan writes itself.
_STATES_BYTES_FIELD = pb.GenerateResponse.DESCRIPTOR.fields_by_name["states_float32_le"].number


def serialize_plan(plan: Any, timing: Any, model: dict[str, str], request_id: int, *,
                   states_bytes: bool = False) -> bytes:
    """`encode_plan(...).SerializeToString()`, without building the trajectory messages for a
    plain plan: the head's bytes, with `states_bytes` the states field, then
    `_trajectories_wire` (protobuf merges concatenated fields, so this parses to the same
    message; the field order differs). The states go into the result in one copy: with 500
    goals and 100 states they are 1 MB, and through a message field and its serialization they
    were copied five times: a sixth of the server's event loop time per request (perf)."""
    if not _is_plain(plan):
        return encode_plan(plan, timing, model, request_id, states_bytes=states_bytes,
                           generic=True).SerializeToString()
    head = _response_head(plan, timing, model, request_id, states_bytes=False)
    parts: list[Any] = [head.SerializeToString()]
    if states_bytes and head.num_samples:
        states = np.ascontiguousarray(plan.states, "<f4")
        parts += [_tag(_STATES_BYTES_FIELD, states.nbytes), states.reshape(-1).view(np.uint8)]
    parts.append(_trajectories_wire(plan, with_states=head.num_samples > 0 and not states_bytes))
    return b"".join(parts)


def encode_plan(plan: Any, timing: Any, model: dict[str, str], request_id: int, *,
                states_bytes: bool = False, generic: bool = False) -> pb.GenerateResponse:
    """Plan arrays -> GenerateResponse: states as packed float32 columns per trajectory, or with
    `states_bytes` as one little-endian float32 `(n, S, 5)` bytes field.

    A plan without Jacobians or a profile is encoded by `_trajectories_wire` (unless `generic`);
    otherwise arrays go in as Python lists (`tolist()` once per array): protobuf iterating numpy
    scalars one by one is about ten times slower.
    """
    n = plan.params.shape[0]
    response = _response_head(plan, timing, model, request_id, states_bytes)
    has_states = response.num_samples > 0 and not states_bytes
    with_jacobians = plan.jacobian_params is not None
    with_profile = plan.controls is not None
    if not generic and _is_plain(plan):
        response.MergeFromString(_trajectories_wire(plan, has_states).tobytes())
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
