"""The numpy wire encoder of plain plans builds the same GenerateResponse as the generic one, as a
message (encode_plan) and as bytes (serialize_plan, what gRPC sends)."""

from __future__ import annotations

import numpy as np
import pytest

from trajgen.engine.planner import Plan
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto_codec import encode_plan, serialize_plan

MODEL = {"name": "default", "version": "test"}


class _Timing:
    queue_ms, compute_ms, batch_rows = 1.25, 0.5, 512


def _plan(n: int, num_samples: int, seed: int) -> Plan:
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, num_samples, 5)).astype(np.float32)
    params = rng.normal(size=(n, 5)).astype(np.float32)
    params[0] = 0.0  # default values: omitted by the generic encoder, explicit in the wire one
    params[-1, 1] = -0.0
    flags = rng.random((3, n)) < 0.5
    return Plan(params=params, states=states,
                endpoint_error=np.abs(rng.normal(size=(n, 3))).astype(np.float32),
                in_domain=flags[0], feasible=flags[1], converged=flags[2])


@pytest.mark.parametrize("n, num_samples", [(1, 0), (7, 2), (500, 100), (3, 1000)])
@pytest.mark.parametrize("states_bytes", [False, True])
def test_wire_encoder_matches_the_generic_encoder(n, num_samples, states_bytes):
    plan = _plan(n, num_samples, seed=n + num_samples)
    fast = encode_plan(plan, _Timing, MODEL, 42, states_bytes=states_bytes)
    generic = encode_plan(plan, _Timing, MODEL, 42, states_bytes=states_bytes, generic=True)
    assert fast == generic
    assert len(fast.trajectories) == n
    if num_samples and not states_bytes:
        np.testing.assert_array_equal(np.array(fast.trajectories[-1].states.kappa_per_m),
                                      plan.states[-1, :, 4])
    assert fast.trajectories[-1].converged == bool(plan.converged[-1])
    assert fast.SerializeToString() == generic.SerializeToString()
    wire = serialize_plan(plan, _Timing, MODEL, 42, states_bytes=states_bytes)
    assert pb.GenerateResponse.FromString(wire) == generic
