"""Security guarantees of docs/security.md: no unsafe deserialisation anywhere in service/, a
constant-time token compare in both transports, every data route and RPC closed without the token
(enumerated from the app and the service descriptor, so a new one is covered automatically),
message size limits on gRPC, CORS off unless allowlisted."""

from __future__ import annotations

import ast
import asyncio
from pathlib import Path

import grpc
import httpx
import pytest
from fastapi.routing import APIRoute
from starlette.routing import Mount, Route

from trajgen.engine.engine import Engine
from trajgen.transports import rest
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb

from ..transports.harness import ServiceThread, make_settings
from . import load

pytestmark = pytest.mark.timeout(120)

SERVICE = Path(__file__).resolve().parents[2] / "service" / "trajgen"
TOKEN = "reliability-token"
SERVICE_DESCRIPTOR = pb.DESCRIPTOR.services_by_name["TrajectoryService"]

# Modules that execute code while deserialising; none may be imported by the service.
UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "marshal", "shelve",
                  "joblib", "jsonpickle"}
# Calls that run or unpickle untrusted data: (object, attribute), object None = a builtin.
UNSAFE_CALLS = {(None, "eval"), (None, "exec"), (None, "__import__"), ("yaml", "load"),
                ("yaml", "unsafe_load"), ("yaml", "full_load"), ("torch", "load"),
                ("pd", "read_pickle"), ("pandas", "read_pickle")}


def _python_files() -> list[Path]:
    files = sorted(SERVICE.rglob("*.py"))
    assert len(files) > 20, "service/ not found"
    return files


def _call_name(node: ast.Call) -> tuple[str | None, str] | None:
    func = node.func
    if isinstance(func, ast.Name):
        return None, func.id
    if isinstance(func, ast.Attribute):
        owner = func.value.id if isinstance(func.value, ast.Name) else None
        return owner, func.attr
    return None


def test_no_pickle_eval_or_unsafe_loaders_in_the_service():
    problems = []
    for path in _python_files():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            where = f"{path.relative_to(SERVICE)}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.Import):
                problems += [f"{where} imports {a.name}" for a in node.names
                             if a.name.split(".")[0] in UNSAFE_MODULES]
            elif isinstance(node, ast.ImportFrom) and node.module:
                if node.module.split(".")[0] in UNSAFE_MODULES:
                    problems.append(f"{where} imports from {node.module}")
            elif isinstance(node, ast.Call):
                name = _call_name(node)
                if name in UNSAFE_CALLS:
                    problems.append(f"{where} calls {name[0] or ''}.{name[1]}")
                if name is not None and name[1] == "load":
                    for kw in node.keywords:  # np.load / jnp.load: pickles only when allowed
                        if kw.arg == "allow_pickle" and not (
                                isinstance(kw.value, ast.Constant) and kw.value.value is False):
                            problems.append(f"{where} calls load(allow_pickle=...) not False")
    assert not problems, problems


def test_model_files_are_safetensors_and_json():
    source = (SERVICE / "model" / "artifact.py").read_text()
    assert "safetensors.numpy.load(" in source and "json.loads(" in source
    assert {p.name for p in (SERVICE / "models" / "default").iterdir()} == {
        "model.json", "weights.safetensors"}


@pytest.mark.parametrize("module", ["rest.py", "grpc_server.py"])
def test_token_is_compared_in_constant_time(module):
    tree = ast.parse((SERVICE / "transports" / module).read_text())
    digests = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
               and _call_name(n) in (("hmac", "compare_digest"), ("secrets", "compare_digest"))]
    assert digests, f"{module} has no compare_digest"

    def mentions_token(node: ast.AST) -> bool:
        return any((isinstance(n, ast.Attribute) and "token" in n.attr.lower())
                   or (isinstance(n, ast.Name) and "token" in n.id.lower())
                   for n in ast.walk(node))

    for node in ast.walk(tree):  # nothing compares a token with ==, != or in
        if isinstance(node, ast.Compare) and not all(
                isinstance(op, (ast.Is, ast.IsNot)) for op in node.ops):
            assert not mentions_token(node), f"{module}:{node.lineno} compares a token"


@pytest.fixture(scope="module")
def locked(small_planner):
    """Auth on, a 64 KiB gRPC receive limit, CORS off."""
    settings = make_settings(api_token=TOKEN, grpc={"max_receive_message_bytes": 65536})
    running = ServiceThread(settings, small_planner).start()
    running.wait_ready()
    yield running
    running.stop()


def _rest_routes(planner) -> list[tuple[str, str]]:
    """(method, path) of every route of a freshly built app (not served; nothing started)."""
    app = rest.create_app(make_settings(api_token=TOKEN), Engine(planner))
    out = []
    for route in app.routes:
        if isinstance(route, Mount):
            out.append(("GET", route.path + "/index.html"))
        elif isinstance(route, (APIRoute, Route)):
            path = route.path.replace("{", "").replace("}", "")
            out += [(m, path) for m in sorted(route.methods or ()) if m != "HEAD"]
    assert ("POST", "/v1/trajectories:generate") in out
    return out


def _exempt(path: str) -> bool:
    return path in rest.AUTH_EXEMPT_PATHS or path.startswith(rest.AUTH_EXEMPT_PREFIXES)


def test_every_rest_route_needs_the_token_except_probes_and_the_page(locked, small_planner):
    version = httpx.get(locked.url + "/v1/model",
                        headers={"authorization": f"Bearer {TOKEN}"}).json()["model"]["version"]
    routes = _rest_routes(small_planner)
    closed = 0
    for method, path in routes:
        for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": TOKEN},
                        {"authorization": f"Basic {TOKEN}"}):
            response = httpx.request(method, locked.url + path, headers=headers, json={})
            if _exempt(path):
                assert response.status_code < 500, (method, path)
                assert version not in response.text, f"{path} leaks model data without a token"
            else:
                assert response.status_code == 401, (method, path, response.status_code)
                assert response.headers["www-authenticate"].startswith("Bearer")
                assert version not in response.text
                closed += 1
    assert closed >= 4 * 4, routes  # generate, vjp, model, docs and whatever came since
    # The exempt prefix cannot be used to reach a route around the check.
    for sneaky in ("/static/../v1/model", "/static/%2e%2e/v1/model", "/static//v1/model",
                   "/healthz/../v1/model"):
        response = httpx.get(locked.url + sneaky)
        assert version not in response.text and response.status_code in (401, 404), sneaky


def _raw_call(target: str, method, payload: bytes | None, metadata) -> grpc.StatusCode:
    """Call `method` with raw request bytes; returns the final status code. For a stream,
    payload None sends nothing (the server must decide on auth before reading a message; a
    client write racing the server's early close fails locally as INTERNAL)."""
    async def body():
        async with grpc.aio.insecure_channel(target) as channel:
            path = f"/{SERVICE_DESCRIPTOR.full_name}/{method.name}"
            if method.client_streaming:
                call = channel.stream_stream(path)(metadata=metadata, timeout=30)
                if payload is not None:
                    await call.write(payload)
                    await call.done_writing()
                return await call.code()
            call = channel.unary_unary(path)(payload or b"", metadata=metadata, timeout=30)
            return await call.code()

    return asyncio.run(body())


@pytest.mark.parametrize("method", list(SERVICE_DESCRIPTOR.methods), ids=lambda m: m.name)
def test_every_rpc_needs_the_token(locked, method):
    for metadata in (None, (("authorization", "Bearer wrong"),), (("authorization", TOKEN),)):
        code = _raw_call(locked.grpc_target, method, None, metadata)
        assert code == grpc.StatusCode.UNAUTHENTICATED, (method.name, metadata, code)
    # With the token the call gets past auth (to validation or an answer).
    code = _raw_call(locked.grpc_target, method, b"", (("authorization", f"Bearer {TOKEN}"),))
    assert code in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT), (method.name, code)


def test_grpc_message_size_limit(locked):
    goals = load.goal_rows(4000)  # about 100 kB > 64 KiB
    payload = load.grpc_request(goals).SerializeToString()
    assert len(payload) > 65536
    generate = SERVICE_DESCRIPTOR.methods_by_name["Generate"]
    code = _raw_call(locked.grpc_target, generate, payload, (("authorization", f"Bearer {TOKEN}"),))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_cors_headers_absent_unless_allowlisted(locked, small_planner):
    auth = {"authorization": f"Bearer {TOKEN}", "origin": "https://evil.example"}
    for method, path in _rest_routes(small_planner):
        response = httpx.request(method, locked.url + path, headers=auth, json={})
        assert not any(h.startswith("access-control-") for h in response.headers), path
        preflight = httpx.options(locked.url + path, headers={
            "origin": "https://evil.example", "access-control-request-method": method})
        assert not any(h.startswith("access-control-") for h in preflight.headers), path
