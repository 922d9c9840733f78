"""Engine results as protobuf messages: the gRPC responses, and REST's `application/x-protobuf`."""

from __future__ import annotations

from typing import Any

import numpy as np

from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb

PROTOBUF_CONTENT_TYPE = "application/x-protobuf"


def model_ref_message(model: dict[str, str]) -> pb.ModelRef:
    """{name, version} -> ModelRef."""
    return pb.ModelRef(name=model["name"], version=model["version"])


def encode_plan(plan: Any, timing: Any, model: dict[str, str], request_id: int, *,
                states_bytes: bool = False) -> pb.GenerateResponse:
    """Plan arrays -> GenerateResponse: states as packed float32 columns per trajectory, or with
    `states_bytes` as one little-endian float32 `(n, S, 5)` bytes field.

    Arrays go in as Python lists (`tolist()` once per array): protobuf iterating numpy scalars
    one by one is about ten times slower.
    """
    n = plan.params.shape[0]
    num_samples = 0 if plan.states is None else plan.states.shape[1]
    has_states = num_samples > 0 and not states_bytes
    states = plan.states.transpose(0, 2, 1).tolist() if has_states else None
    params, errors = plan.params.tolist(), plan.endpoint_error.tolist()
    in_domain, feasible = plan.in_domain.tolist(), plan.feasible.tolist()
    converged = plan.converged.tolist()
    with_jacobians = plan.jacobian_params is not None
    if with_jacobians:
        jp = plan.jacobian_params.reshape(n, -1).tolist()
        js = plan.jacobian_states.reshape(n, -1).tolist()
    response = pb.GenerateResponse(
        model=model_ref_message(model), request_id=request_id,
        timing=pb.Timing(queue_ms=timing.queue_ms, compute_ms=timing.compute_ms,
                         batch_rows=int(timing.batch_rows)), num_samples=num_samples)
    if states_bytes and num_samples:
        response.states_float32_le = np.ascontiguousarray(plan.states, "<f4").tobytes()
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
    return response
