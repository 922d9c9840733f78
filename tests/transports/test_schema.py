"""schema.goal_rows (gRPC's bulk goal check) against the pydantic validation it stands in for."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trajgen import limits
from trajgen.errors import InvalidRequest
from trajgen.transports import schema
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb


def _messages(rows) -> list[pb.Goal]:
    return [pb.Goal(x=r[0], y=r[1], theta=r[2], kappa0=r[3], kappa_f=r[4]) for r in rows]


def _pydantic(goals):
    return schema.validate(schema._Goals, {"goals": goals}, from_attributes=True).goal_array()


def test_valid_goals_give_the_same_rows():
    rng = np.random.default_rng(3)
    rows = rng.uniform(-1, 1, size=(500, 5)) * [limits.MAX_GOAL_XY_M, 5, limits.MAX_GOAL_THETA_RAD,
                                                 limits.MAX_GOAL_KAPPA, 1]
    rows[0] = [limits.MAX_GOAL_XY_M, -limits.MAX_GOAL_XY_M, limits.MAX_GOAL_THETA_RAD,
               -limits.MAX_GOAL_KAPPA, limits.MAX_GOAL_KAPPA]  # every bound is inclusive
    goals = _messages(rows)
    fast = schema.goal_rows(goals)
    assert fast.dtype == np.float32 and fast.shape == (500, 5)
    np.testing.assert_array_equal(fast, _pydantic(goals))


@pytest.mark.parametrize("index, field, value", [
    (3, "x", math.nan), (0, "y", math.inf), (7, "theta", limits.MAX_GOAL_THETA_RAD * 1.0001),
    (1, "kappa0", -limits.MAX_GOAL_KAPPA - 1), (9, "kappa_f", -math.inf),
])
def test_a_bad_goal_gets_pydantics_error(index, field, value):
    goals = _messages(np.zeros((10, 5)) + [3.0, 0.0, 0.0, 0.0, 0.0])
    setattr(goals[index], field, value)
    with pytest.raises(InvalidRequest) as fast:
        schema.goal_rows(goals)
    with pytest.raises(InvalidRequest) as slow:
        _pydantic(goals)
    assert fast.value.field == slow.value.field == f"goals[{index}].{field}"
    assert str(fast.value) == str(slow.value)


@pytest.mark.parametrize("count", [0, limits.MAX_GOALS_PER_REQUEST + 1])
def test_goal_count_limits(count):
    with pytest.raises(InvalidRequest) as caught:
        schema.goal_rows(_messages(np.ones((count, 5))))
    assert caught.value.field == "goals"
