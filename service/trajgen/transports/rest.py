"""REST transport: `create_app(settings, engine)`; routes decode, call the engine, encode.

Errors are RFC 9457 problem documents through the one ERROR_TABLE. An ASGI guard in front of the
app answers 401 (bearer token, when auth is on) and 413 (body size) before a body is parsed.
"""

from __future__ import annotations

import hmac
from pathlib import Path
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException
from starlette.middleware.cors import CORSMiddleware
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Receive, Scope, Send

from trajgen.config import Settings
from trajgen.engine.engine import Engine
from trajgen import limits
from trajgen.errors import Overloaded, TrajgenError
from trajgen.transports import schema
from trajgen.transports.errors import PROBLEM_CONTENT_TYPE, lookup, problem, problem_for
from trajgen.transports.proto_codec import PROTOBUF_CONTENT_TYPE, serialize_plan

# Probes and scrapes never need the token (a kubelet or Prometheus has none); nor does the
# dashboard page and its files, which hold no data (the page sends the token on its API calls).
AUTH_EXEMPT_PATHS = frozenset({"/healthz", "/readyz", "/metrics", "/"})
# A prefix is safe to exempt: routing sees the same raw path, so "/static/../v1/model" reaches
# StaticFiles (which refuses to leave its directory), never a route.
AUTH_EXEMPT_PREFIXES = ("/static/",)
STATIC_DIR = Path(__file__).parent / "static"
_ORJSON = orjson.OPT_SERIALIZE_NUMPY


class OrjsonResponse(Response):
    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return orjson.dumps(content, option=_ORJSON)


def _problem_response(body: dict[str, Any], headers: dict[str, str] | None = None) -> Response:
    return Response(orjson.dumps(body), status_code=body["status"], headers=headers,
                    media_type=PROBLEM_CONTENT_TYPE)


def _auth_exempt(path: str) -> bool:
    return path in AUTH_EXEMPT_PATHS or path.startswith(AUTH_EXEMPT_PREFIXES)


def _error_response(exc: BaseException) -> Response:
    body = problem_for(exc)
    headers = None
    retry = getattr(exc, "retry_after_s", None)
    if lookup(exc).http_status == 429 and retry is not None:
        headers = {"Retry-After": str(max(1, round(retry + 0.5)))}  # whole seconds (RFC 9110)
    return _problem_response(body, headers)


class _Guard:
    """Bearer token (constant-time compare), body-size limit and in-flight bound, ahead of routing
    and parsing.

    In flight = a POST whose body has fully arrived and whose response has not started: the part
    that costs CPU (parse, validate, plan, encode). A POST arriving while `max_in_flight` are in
    flight gets 429 at once, without its body being read. A client still sending its body, or
    slowly reading its response, holds no slot, so slow clients cannot lock others out.
    """

    def __init__(self, app: ASGIApp, *, token: str | None, max_body_bytes: int,
                 max_in_flight: int, rejected: Any) -> None:
        self.app = app
        self.rejected = rejected  # a Prometheus counter of the refusals
        self.token = token.encode() if token else None
        self.max_body_bytes = max_body_bytes
        self.max_in_flight = max_in_flight
        self.in_flight = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope["headers"])
        if self.token is not None and not _auth_exempt(scope["path"]) \
                and scope["method"] != "OPTIONS":
            given = headers.get(b"authorization", b"")
            scheme, _, value = given.partition(b" ")
            if scheme.lower() != b"bearer" or not hmac.compare_digest(value.strip(), self.token):
                body = problem(401, "missing or wrong bearer token", title="Unauthenticated")
                response = _problem_response(body, {"WWW-Authenticate": 'Bearer realm="trajgen"'})
                return await response(scope, receive, send)
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_body_bytes:
            return await self._too_large(scope, receive, send)
        if scope["method"] == "POST" and self.in_flight >= self.max_in_flight:
            self.rejected.inc()
            busy = Overloaded(f"{self.in_flight} requests in progress (limit "
                              f"{self.max_in_flight}); retry shortly",
                              retry_after_s=limits.IN_FLIGHT_RETRY_AFTER_S)
            return await _error_response(busy)(scope, receive, send)
        seen = 0
        limit = self.max_body_bytes
        counting = False

        def release() -> None:
            nonlocal counting
            if counting:
                counting = False
                self.in_flight -= 1

        async def counted() -> dict[str, Any]:
            nonlocal seen, counting
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:  # chunked bodies without Content-Length
                    raise HTTPException(413, f"request body larger than {limit} bytes")
                if not message.get("more_body", False) and not counting:
                    counting = True
                    self.in_flight += 1
            return message

        async def sending(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                release()  # the CPU work is done; a slow reader must not hold a slot
            await send(message)

        try:
            await self.app(scope, counted, sending)
        finally:
            release()

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        body = problem(413, f"request body larger than {self.max_body_bytes} bytes",
                       title="Payload too large")
        await _problem_response(body)(scope, receive, send)


def create_app(settings: Settings, engine: Engine) -> FastAPI:
    """The REST app over a shared engine (the caller starts and stops the engine)."""
    app = FastAPI(title="trajgen", version=schema.model_ref(engine.planner)["version"],
                  description="Cubic-spiral trajectory generation (IRBFN) for car-like robots.")
    model = schema.model_ref(engine.planner)
    errors = {code: {"model": schema.Problem, "description": text} for code, text in (
        (400, "invalid request; `field` names it"), (401, "auth on and no or a wrong token"),
        (413, "body too large"), (429, "overloaded; see Retry-After"),
        (503, "not ready or draining"), (504, "deadline passed while queued"))}

    @app.exception_handler(TrajgenError)
    async def _trajgen_error(request: Request, exc: TrajgenError) -> Response:
        return _error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
        return _error_response(schema.invalid_from(exc.errors()))

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException) -> Response:
        return _problem_response(problem(exc.status_code, str(exc.detail)), exc.headers)

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> Response:
        return _error_response(exc)

    @app.post("/v1/trajectories:generate", response_class=OrjsonResponse,
              responses={200: {"model": schema.GenerateResponse, "content": {
                  PROTOBUF_CONTENT_TYPE: {"schema": {"type": "string", "format": "binary"}}}},
                  **errors})
    async def generate(body: schema.GenerateRequest, request: Request) -> Response:
        """Trajectories for up to 4096 goals, one per goal in order.

        With `Accept: application/x-protobuf` the body is the gRPC `trajgen.v1.GenerateResponse`
        message (packed float32 states: about a quarter of the JSON size).
        """
        plan, timing = await engine.generate(body.goal_array(), body.variant(),
                                             timeout_s=body.timeout_s,
                                             priority=body.priority_level(),
                                             profile=body.profile_columns())
        if PROTOBUF_CONTENT_TYPE in request.headers.get("accept", ""):
            return Response(serialize_plan(plan, timing, model, 0), media_type=PROTOBUF_CONTENT_TYPE)
        return OrjsonResponse(schema.plan_to_dict(plan, timing, model))

    @app.post("/v1/trajectories:vjp", response_class=OrjsonResponse,
              responses={200: {"model": schema.VjpResponse}, **errors})
    async def vjp(body: schema.VjpRequest) -> OrjsonResponse:
        """Gradient of a loss of the states with respect to the goals (reverse mode)."""
        grads = await engine.vjp(body.goal_array(), body.cotangent_array(),
                                 refine_steps=body.refine_steps, timeout_s=body.timeout_s,
                                 **body.control_options())
        return OrjsonResponse({"model": model, "goal_gradients": grads})

    @app.post("/v1/goals:optimize", response_class=OrjsonResponse,
              responses={200: {"model": schema.OptimizeResponse}, **errors})
    async def optimize_goals(body: schema.OptimizeRequest) -> OrjsonResponse:
        """Improve candidate goals by gradient steps on a cost of their trajectories.

        See docs/goal-selection.md for the cost terms, the loop and its bounds.
        """
        result = await engine.optimize(body.goal_array(), body.cost_spec(),
                                       timeout_s=body.timeout_s, **body.options())
        return OrjsonResponse(schema.optimize_to_dict(result, model))

    @app.get("/v1/model", response_class=OrjsonResponse)
    async def get_model() -> OrjsonResponse:
        """Model version, trained domain, architecture, accuracy, batch settings and limits."""
        return OrjsonResponse(schema.model_info(engine.planner, engine.config, settings))

    @app.get("/healthz", response_class=OrjsonResponse)
    async def healthz() -> OrjsonResponse:
        """Liveness: the process answers and the device thread is not stuck."""
        health = engine.health()
        stuck = engine.ready and not health["alive"]
        return OrjsonResponse(health, status_code=503 if stuck else 200)

    @app.get("/readyz", response_class=OrjsonResponse)
    async def readyz() -> OrjsonResponse:
        """Readiness: model loaded and every bucket warmed up; 503 while warming or draining."""
        return OrjsonResponse({"ready": engine.ready}, status_code=200 if engine.ready else 503)

    @app.get("/metrics")
    async def metrics() -> Response:
        """Prometheus metrics of the engine."""
        return Response(generate_latest(engine.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        """The dashboard (plain HTML/JS under /static, same origin: no CORS needed)."""
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    token = settings.api_token.get_secret_value() if settings.api_token else None
    app.add_middleware(_Guard, token=token, max_body_bytes=settings.http.max_body_bytes,
                       max_in_flight=settings.http.max_in_flight,
                       rejected=engine.metrics.in_flight_rejections.labels("rest"))
    if settings.http.cors_origins:  # outermost, so 401/413 answers carry the CORS headers too
        app.add_middleware(CORSMiddleware, allow_origins=settings.http.cors_origins,
                           allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type", "Accept"])
    return app
