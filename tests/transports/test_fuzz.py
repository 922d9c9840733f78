"""Fuzz the REST API from its own OpenAPI schema (hypothesis, fixed seed, bounded cases):
never a 5xx, every rejection an application/problem+json naming a field."""

from __future__ import annotations

import json
import math

import httpx
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from trajgen.engine.planner import Planner

from .harness import TEST_BUCKETS, ServiceThread, make_settings

pytestmark = pytest.mark.timeout(180)

# Valid values of the fields that select a compiled variant stay within what is warm (a new
# variant compiles for seconds); everything else, and every invalid value, is drawn freely.
WARM_CHOICES = {"num_samples": [8], "jacobians": [False], "refine_steps": [0], "vehicle": [None],
                "speed_profile": [None]}
JUNK = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                max_size=3),
    max_leaves=6)


@pytest.fixture(scope="module")
def service():
    running = ServiceThread(make_settings(), Planner.load(buckets=TEST_BUCKETS), grpc=False).start()
    running.wait_ready()
    yield running
    running.stop()


def _resolve(schemas, node):
    if "$ref" in node:
        return schemas[node["$ref"].rsplit("/", 1)[1]]
    if "anyOf" in node:
        options = [o for o in node["anyOf"] if o.get("type") != "null"]
        return _resolve(schemas, options[0]) if options else {"type": "null"}
    return node


def _from_schema(schemas, node, depth=0):
    """Values around a JSON-schema node: in range, just outside, wrong type."""
    node = _resolve(schemas, node)
    kind = node.get("type")
    if kind == "number":
        low, high = node.get("minimum", -1e3), node.get("maximum", 1e3)
        inside = st.floats(min_value=low, max_value=high, allow_nan=False)
        edges = st.sampled_from([low, high, math.nextafter(high, math.inf),
                                 math.nextafter(low, -math.inf), math.nan, math.inf, -math.inf])
        return st.one_of(inside, inside, edges, JUNK)
    if kind == "integer":
        low, high = node.get("minimum", -10), node.get("maximum", 10)
        return st.one_of(st.integers(low - 3, high + 3), JUNK)
    if kind == "boolean":
        return st.one_of(st.booleans(), JUNK)
    if kind == "string":
        return st.one_of(st.sampled_from(node.get("enum", ["x"])), st.text(max_size=8), JUNK)
    if kind == "array":
        items = _from_schema(schemas, node.get("items", {}), depth + 1)
        low, high = node.get("minItems", 0), min(node.get("maxItems", 70), 70)
        return st.one_of(st.lists(items, min_size=low, max_size=high), JUNK)
    if kind == "object" and depth < 4:
        return st.one_of(_object(schemas, node, depth + 1), JUNK)
    return JUNK


def _object(schemas, node, depth=0):
    required = set(node.get("required", ()))
    fields = {}
    for name, prop in node.get("properties", {}).items():
        if name in WARM_CHOICES:
            value = st.one_of(st.sampled_from(WARM_CHOICES[name]),
                              _from_schema(schemas, prop, depth).filter(
                                  lambda v, n=name: v not in WARM_CHOICES[n]
                                  and not isinstance(v, (dict, bool))))
        else:
            value = _from_schema(schemas, prop, depth)
        fields[name] = value if name in required else st.one_of(st.just(...), value)
    extra = st.dictionaries(st.sampled_from(["extra", "nums"]), JUNK, max_size=1)
    return st.tuples(st.fixed_dictionaries(fields), extra).map(
        lambda pair: {**{k: v for k, v in pair[0].items() if v is not ...}, **pair[1]})


def test_no_5xx_and_every_rejection_is_a_problem(service):
    spec = httpx.get(service.url + "/openapi.json").json()
    schemas = spec["components"]["schemas"]
    bodies = st.one_of(_object(schemas, schemas["GenerateRequest"]), JUNK)
    client = httpx.Client(base_url=service.url, timeout=30)
    seen: set[int] = set()

    @seed(20261213)
    @settings(max_examples=150, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(bodies)
    def check(body):
        response = client.post("/v1/trajectories:generate", content=json.dumps(body),
                               headers={"content-type": "application/json"})
        assert response.status_code < 500, (body, response.text)
        seen.add(response.status_code)
        if response.status_code != 200:
            assert response.status_code == 400, (body, response.text)
            assert response.headers["content-type"].startswith("application/problem+json")
            problem = response.json()
            assert problem["status"] == 400 and problem["field"], (body, problem)

    try:
        check()
    finally:
        client.close()
    assert seen == {200, 400}, seen  # both valid and invalid requests were drawn
    assert httpx.get(service.url + "/readyz").status_code == 200
