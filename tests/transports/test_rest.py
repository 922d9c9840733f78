"""REST against a real uvicorn server on a loopback port, with httpx and the bundled model."""

from __future__ import annotations

import asyncio
import functools
import gc
import json

import httpx
import numpy as np
import pytest

from trajgen.engine.planner import Variant
from trajgen.limits import MAX_GOALS_PER_REQUEST
from trajgen.transports.errors import PROBLEM_CONTENT_TYPE

from .harness import TEST_BUCKETS, ServiceThread, make_settings

pytestmark = pytest.mark.timeout(120)

TOKEN = "s3cret-token"
GOALS = np.array([[5.0, 1.0, 0.2, 0.0, 0.0], [3.0, -2.0, -0.5, 0.3, 0.1],
                  [8.0, 0.5, 0.1, -0.2, 0.0]])
# The first request of a variant waits while the service compiles it: seconds on a loaded CPU.
CLIENT_TIMEOUT_S = 60.0
_post = functools.partial(httpx.post, timeout=CLIENT_TIMEOUT_S)
_get = functools.partial(httpx.get, timeout=CLIENT_TIMEOUT_S)


def _body(goals=GOALS, **options):
    names = ("x", "y", "theta", "kappa0", "kappa_f")
    return {"goals": [dict(zip(names, map(float, g))) for g in goals], **options}


@pytest.fixture(scope="module")
def service(planner):
    running = ServiceThread(make_settings(), planner, grpc=False).start()
    running.wait_ready()
    yield running
    running.stop()


@pytest.fixture(scope="module")
def strict(planner):
    """Auth on, small body limit, small queue, one CORS origin."""
    settings = make_settings(api_token=TOKEN, http={"max_body_bytes": 20_000,
                                                    "cors_origins": ["https://ok.example"]},
                             batcher={"max_queue_rows": 64, "max_delay_s": 0.0})
    running = ServiceThread(settings, planner, grpc=False).start()
    running.wait_ready()
    yield running
    running.stop()


def _states(trajectory):
    st = trajectory["states"]
    return np.stack([st[k] for k in ("s", "x", "y", "theta", "kappa")], axis=-1)


def _assert_problem(response, status, field=None):
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM_CONTENT_TYPE)
    body = response.json()
    assert body["status"] == status and body["title"] and body["type"]
    if field is not None:
        assert body["field"] == field, body
    return body


@pytest.mark.parametrize("options", [
    {"num_samples": 8},
    {"num_samples": 8, "jacobians": True, "refine_steps": 2},
], ids=["plain", "jacobians+refine"])
def test_generate_matches_the_planner(service, planner, options):
    # the planner first: it compiles the variant, which the server's engine then shares
    expected = planner.generate(GOALS, num_samples=8, jacobians=options.get("jacobians", False),
                                refine_steps=options.get("refine_steps", 0))
    response = _post(service.url + "/v1/trajectories:generate", json=_body(**options))
    assert response.status_code == 200, response.text
    data = response.json()
    assert len(data["trajectories"]) == len(GOALS)
    assert set(data["timing"]) == {"queue_ms", "compute_ms", "batch_rows"}
    assert data["model"]["name"] and data["model"]["version"]
    for i, t in enumerate(data["trajectories"]):
        got = [t["params"][k] for k in ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length")]
        np.testing.assert_allclose(got, expected.params[i], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(_states(t), expected.states[i], rtol=1e-6, atol=1e-7)
        err = [t["endpoint_error"][k] for k in ("x", "y", "theta")]
        np.testing.assert_allclose(err, expected.endpoint_error[i], rtol=1e-6, atol=1e-7)
        assert t["in_domain"] == bool(expected.in_domain[i])
        assert t["feasible"] == bool(expected.feasible[i])
        assert t["converged"] == bool(expected.converged[i])
        if options.get("jacobians"):
            np.testing.assert_allclose(t["jacobians"]["params"], expected.jacobian_params[i],
                                       rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(t["jacobians"]["states"], expected.jacobian_states[i],
                                       rtol=1e-6, atol=1e-7)
        else:
            assert t["jacobians"] is None


def test_protobuf_response_option_carries_the_same_numbers(service):
    from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb

    url = service.url + "/v1/trajectories:generate"
    body = _body(num_samples=8)
    as_json = _post(url, json=body).json()
    response = _post(url, json=body, headers={"accept": "application/x-protobuf"})
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/x-protobuf"
    message = pb.GenerateResponse.FromString(response.content)
    assert len(message.trajectories) == len(GOALS)
    for t, j in zip(message.trajectories, as_json["trajectories"]):
        np.testing.assert_array_equal(t.states.x_m, np.float32(j["states"]["x"]))
        assert t.params.arc_length_m == np.float32(j["params"]["arc_length"])


def test_zero_samples_returns_no_states(service):
    response = _post(service.url + "/v1/trajectories:generate",
                          json=_body(GOALS[:1, :3], num_samples=0))
    assert response.status_code == 200, response.text
    assert response.json()["trajectories"][0]["states"] is None


def test_vjp_matches_the_planner(service, planner):
    cot = np.random.default_rng(0).normal(size=(len(GOALS), 8, 4))
    expected = planner.vjp(GOALS, cot, refine_steps=1)  # compiles first (see above)
    response = _post(service.url + "/v1/trajectories:vjp",
                          json=_body(state_cotangents=cot.tolist(), refine_steps=1))
    assert response.status_code == 200, response.text
    np.testing.assert_allclose(response.json()["goal_gradients"], expected, rtol=1e-5, atol=1e-6)


GOOD_GOAL = {"x": 5.0, "y": 1.0, "theta": 0.2}
BAD_INPUTS = [
    ("no goals", {"num_samples": 8}, "goals"),
    ("empty goals", {"goals": []}, "goals"),
    ("too many goals", {"goals": [GOOD_GOAL] * (MAX_GOALS_PER_REQUEST + 1)}, "goals"),
    ("NaN", '{"goals": [{"x": NaN, "y": 1, "theta": 0}]}', "goals[0].x"),
    ("inf", '{"goals": [{"x": 5, "y": 1e999, "theta": 0}]}', "goals[0].y"),
    ("x out of bounds", {"goals": [GOOD_GOAL, {**GOOD_GOAL, "x": 5000.0}]}, "goals[1].x"),
    ("theta out of bounds", {"goals": [{**GOOD_GOAL, "theta": 4.0}]}, "goals[0].theta"),
    ("kappa out of bounds", {"goals": [{**GOOD_GOAL, "kappa0": 50.0}]}, "goals[0].kappa0"),
    ("string number", {"goals": [{**GOOD_GOAL, "x": "5"}]}, "goals[0].x"),
    ("missing theta", {"goals": [{"x": 5.0, "y": 1.0}]}, "goals[0].theta"),
    ("unknown field", {"goals": [GOOD_GOAL], "sample": 3}, "sample"),
    ("num_samples too large", {"goals": [GOOD_GOAL], "num_samples": 1001}, "num_samples"),
    ("num_samples one", {"goals": [GOOD_GOAL], "num_samples": 1}, "num_samples"),
    ("refine_steps too large", {"goals": [GOOD_GOAL], "refine_steps": 11}, "refine_steps"),
    ("negative wheelbase", {"goals": [GOOD_GOAL], "vehicle": {"wheelbase": -1.0}},
     "vehicle.wheelbase"),
    ("steering angle", {"goals": [GOOD_GOAL], "vehicle": {"max_steering_angle": 2.0}},
     "vehicle.max_steering_angle"),
    ("priority", {"goals": [GOOD_GOAL], "priority": "urgent"}, "priority"),
    ("timeout", {"goals": [GOOD_GOAL], "timeout_ms": 0}, "timeout_ms"),
    ("jacobians not a bool", {"goals": [GOOD_GOAL], "jacobians": "yes"}, "jacobians"),
    ("not JSON", '{"goals": [', "body"),
    ("not an object", "[1, 2]", "body"),
]


@pytest.mark.parametrize("body,field", [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_400_naming_the_field(service, body, field):
    url = service.url + "/v1/trajectories:generate"
    if isinstance(body, str):
        response = _post(url, content=body, headers={"content-type": "application/json"})
    else:
        response = _post(url, json=body)
    _assert_problem(response, 400, field)
    assert _post(url, json=_body(num_samples=8)).status_code == 200  # still serving


@pytest.mark.parametrize("cot,field", [
    (np.zeros((2, 8, 4)).tolist(), "state_cotangents"),
    (np.zeros((3, 8, 3)).tolist(), "state_cotangents[0][0]"),
    ([[[0.0] * 4] * 8, [[0.0] * 4] * 8, [[0.0] * 4] * 7], "state_cotangents[2]"),
    ('NaN', "state_cotangents[0][0][0]"),
], ids=["rows", "width", "ragged", "nan"])
def test_bad_vjp_input_is_400_naming_the_field(service, cot, field):
    body = json.dumps(_body())[:-1] + ', "state_cotangents": ' + (
        '[[[NaN, 0, 0, 0], [0, 0, 0, 0]]]' if cot == 'NaN' else json.dumps(cot)) + "}"
    response = _post(service.url + "/v1/trajectories:vjp", content=body,
                          headers={"content-type": "application/json"})
    _assert_problem(response, 400, field)


def test_oversize_body_is_413(strict):
    auth = {"authorization": f"Bearer {TOKEN}"}
    big = _body(np.tile(GOALS, (200, 1)))  # ~ 30 kB > 20 kB
    _assert_problem(_post(strict.url + "/v1/trajectories:generate", json=big, headers=auth),
                    413)

    def chunks():  # no Content-Length: counted while read
        data = json.dumps(big).encode()
        for i in range(0, len(data), 4096):
            yield data[i:i + 4096]

    response = _post(strict.url + "/v1/trajectories:generate", content=chunks(),
                          headers={**auth, "content-type": "application/json"})
    _assert_problem(response, 413)
    ok = _post(strict.url + "/v1/trajectories:generate", json=_body(num_samples=8),
                    headers=auth)
    assert ok.status_code == 200, ok.text
    assert _get(strict.url + "/v1/model", headers=auth).json()["limits"][
        "max_body_bytes"] == 20_000


def test_auth_on_requires_the_bearer_token(strict):
    url = strict.url + "/v1/trajectories:generate"
    body = _body(num_samples=8)
    _assert_problem(_post(url, json=body), 401)
    _assert_problem(_post(url, json=body, headers={"authorization": "Bearer wrong"}), 401)
    _assert_problem(_post(url, json=body, headers={"authorization": TOKEN}), 401)
    _assert_problem(_get(strict.url + "/v1/model"), 401)
    assert _post(url, json=body, headers={"authorization": f"Bearer {TOKEN}"}).status_code == 200
    for path in ("/healthz", "/readyz", "/metrics"):
        assert _get(strict.url + path).status_code == 200, path


def test_auth_off_needs_no_token(service):
    assert _post(service.url + "/v1/trajectories:generate",
                      json=_body(num_samples=8)).status_code == 200
    assert _get(service.url + "/v1/model").status_code == 200


def test_cors_is_off_by_default_and_follows_the_allowlist(service, strict):
    preflight = {"origin": "https://ok.example", "access-control-request-method": "POST"}
    off = httpx.options(service.url + "/v1/trajectories:generate", headers=preflight)
    assert "access-control-allow-origin" not in off.headers
    on = httpx.options(strict.url + "/v1/trajectories:generate", headers=preflight)
    assert on.headers.get("access-control-allow-origin") == "https://ok.example"
    other = httpx.options(strict.url + "/v1/trajectories:generate",
                          headers={**preflight, "origin": "https://evil.example"})
    assert "access-control-allow-origin" not in other.headers


def test_request_past_its_deadline_is_504(service):
    # A variant not compiled yet takes about a second to compile (on the engine's compile
    # thread): the request's 50 ms pass while it waits for that, and it gets 504.
    response = _post(service.url + "/v1/trajectories:generate",
                          json=_body(GOALS[:1], num_samples=5, timeout_ms=50), timeout=30)
    _assert_problem(response, 504)
    # still serving (behind the compile still running: a generous deadline)
    ok = _post(service.url + "/v1/trajectories:generate",
                    json=_body(num_samples=8, timeout_ms=30_000), timeout=30)
    assert ok.status_code == 200, ok.text


def test_overload_is_429_with_retry_after_never_500(strict):
    goals = np.tile(GOALS, (21, 1))[:60]  # 60 rows of a 64-row queue: one at a time fits

    async def storm():
        async with httpx.AsyncClient(headers={"authorization": f"Bearer {TOKEN}"},
                                     timeout=30) as client:
            return await asyncio.gather(*(
                client.post(strict.url + "/v1/trajectories:generate",
                            json=_body(goals, num_samples=8, priority="bulk"))
                for _ in range(24)))

    responses = asyncio.run(storm())
    codes = [r.status_code for r in responses]
    assert set(codes) <= {200, 429}, codes
    assert 429 in codes and 200 in codes, codes
    rejected = next(r for r in responses if r.status_code == 429)
    _assert_problem(rejected, 429)
    assert int(rejected.headers["retry-after"]) >= 1


def test_readiness_is_503_until_warm_up_completes(planner):
    # A variant the planner has not compiled: warm-up takes a while, readiness says 503 meanwhile.
    gc.unfreeze()  # (an earlier service in this process froze it)
    running = ServiceThread(make_settings(), planner, grpc=False,
                            warmup_variants=(Variant(num_samples=9),)).start()
    try:
        assert _get(running.url + "/readyz").status_code == 503
        assert _get(running.url + "/healthz").status_code == 200
        _assert_problem(_post(running.url + "/v1/trajectories:generate",
                                   json=_body(num_samples=8)), 503)
        running.wait_ready()
        # once warm, what was loaded is out of the collector's sight (no 50 ms full collections)
        assert gc.get_freeze_count() > 0
        assert _post(running.url + "/v1/trajectories:generate",
                          json=_body(num_samples=9)).status_code == 200
    finally:
        running.stop()


def test_model_metrics_docs(service):
    model = _get(service.url + "/v1/model").json()
    assert model["limits"]["max_goals_per_request"] == MAX_GOALS_PER_REQUEST
    assert model["trained_domain"]["inputs"] == ["x", "y", "theta", "kappa0"]
    assert model["batching"]["bucket_sizes"] == list(TEST_BUCKETS)
    assert model["accuracy"]["validation_mse"] > 0
    assert model["architecture"]["kernels"] == "native"  # the CPU kernels are built here
    assert len(model["model"]["version"]) == 12  # from the weights' SHA-256
    metrics = _get(service.url + "/metrics")
    assert metrics.status_code == 200
    assert 'trajgen_requests_total{outcome="ok"}' in metrics.text
    spec = _get(service.url + "/openapi.json").json()
    assert "/v1/trajectories:generate" in spec["paths"]
    goal = spec["components"]["schemas"]["Goal"]["properties"]
    assert all(goal[k].get("description") for k in ("x", "y", "theta", "kappa0", "kappa_f"))
    assert _get(service.url + "/docs").status_code == 200
    assert "trajgen dashboard" in _get(service.url + "/").text
    _assert_problem(_get(service.url + "/v1/nothing"), 404)
    _assert_problem(_get(service.url + "/v1/trajectories:generate"), 405)

