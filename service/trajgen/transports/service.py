"""Both transports over one engine on one event loop: what `trajgen serve` runs (and tests too).

Start-up: check the compile cache, bind REST and gRPC (either fails: StartupError, and nothing is
left bound), readiness 503 and health NOT_SERVING, compile every bucket on a worker
thread (the loop keeps answering probes), start the engine, then turn ready on. Shutdown (the
`stop` event; SIGTERM/SIGINT in `trajgen serve`): readiness 503 and health NOT_SERVING at once,
queued work finishes within drain_grace_s, then both servers close.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import os
import socket
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import uvicorn

from trajgen.config import Settings
from trajgen.errors import StartupError
from trajgen.engine.engine import Engine
from trajgen.engine.planner import Planner, Variant

# Variants compiled before readiness: the default plain variant (others compile on first use).
WARMUP_VARIANTS = (Variant(),)


class Ports(NamedTuple):
    """The ports actually bound (settings may ask for 0: any free port)."""

    http: int
    grpc: int | None


def prepare_compile_cache(path: Path) -> None:
    """Check that `path` is a directory this process can write and others cannot, then turn the
    persistent JAX compilation cache on there (process-wide). Raises StartupError.

    JAX loads compiled executables from the cache without verifying them (its docs: a cache
    others can write to lets them run code in this process), so a world-writable one is refused.
    """
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not path.is_dir():
            raise StartupError(f"compile cache {path}: not a directory")
        if path.stat().st_mode & stat.S_IWOTH:
            raise StartupError(f"compile cache {path}: writable by every user; JAX runs the "
                               "executables it finds there, so only the service may write it")
        with tempfile.NamedTemporaryFile(dir=path, prefix=".trajgen-write-check-"):
            pass
    except OSError as exc:
        raise StartupError(f"compile cache {path}: not writable "
                           f"({exc.strerror or type(exc).__name__})") from exc
    import jax

    jax.config.update("jax_compilation_cache_dir", os.fspath(path))
    # JAX caches only compiles slower than 1 s by default; a CPU compiles some buckets faster,
    # and every bucket skipped is compiled again on each start.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _bind_http(host: str, port: int) -> socket.socket:
    """The REST listening socket, bound here (uvicorn would sys.exit on a failed bind)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: rebind past TIME_WAIT
    # Accepted connections inherit it: uvicorn serving a socket given to it leaves Nagle on, and
    # a response written as head + body then waits for the client's delayed ACK (40 ms).
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise StartupError(f"REST cannot listen on {host}:{port}: "
                           f"{exc.strerror or type(exc).__name__}") from exc
    return sock


class _Server(uvicorn.Server):
    """uvicorn without its own signal handling: the service owns SIGTERM/SIGINT and the drain."""

    def capture_signals(self):  # type: ignore[override]
        return contextlib.nullcontext()


async def run_service(settings: Settings, planner: Planner, *, stop: asyncio.Event,
                      on_ports: Callable[[Ports, Engine], None] | None = None,
                      on_ready: Callable[[], None] | None = None,
                      warmup_variants: tuple[Variant, ...] = WARMUP_VARIANTS,
                      grpc: bool = True) -> None:
    """Serve until `stop` is set, then drain and return.

    Args:
      settings: the service settings.
      planner: the loaded model.
      stop: set it to drain and exit.
      on_ports: called once both servers listen (before warm-up), with the bound ports.
      on_ready: called once warm-up is done and readiness is on.
      warmup_variants: compiled before readiness turns on.
      grpc: also serve gRPC.
    """
    from trajgen.transports.rest import create_app

    if settings.compile_cache_dir is not None:
        prepare_compile_cache(settings.compile_cache_dir)
    config = settings.batcher.to_config()
    if config.max_batch_rows > planner.buckets[-1]:  # a batch must fit the largest compiled bucket
        config = dataclasses.replace(config, max_batch_rows=planner.buckets[-1])
    engine = Engine(planner, config, warmup_variants=warmup_variants,
                    colocate_threads=settings.colocate_threads)
    http = _Server(uvicorn.Config(create_app(settings, engine), host=settings.host,
                                  port=settings.http.port, log_level="warning", lifespan="off",
                                  access_log=False))
    http_socket = _bind_http(settings.host, settings.http.port)
    grpc_server = health = None
    grpc_port = None
    if grpc:
        from trajgen.transports.grpc_server import create_server

        try:
            grpc_server, grpc_port = create_server(settings, engine)
        except BaseException:
            http_socket.close()  # never a half-started service holding one port
            raise
        health = grpc_server.trajgen_health  # type: ignore[attr-defined]
        await health.serving(False)
        await grpc_server.start()
    http_task = asyncio.create_task(http.serve(sockets=[http_socket]))
    try:
        while not http.started:
            if http_task.done():
                await http_task  # re-raise the bind error
                raise RuntimeError("the HTTP server exited before it started")
            await asyncio.sleep(0.01)
        http_port = http.servers[0].sockets[0].getsockname()[1]
        if on_ports is not None:
            on_ports(Ports(http_port, grpc_port), engine)
        # Compile off the loop so probes answer 503 meanwhile; engine.start then finds it compiled.
        await asyncio.to_thread(planner.warmup, list(warmup_variants))
        await engine.start()
        # Everything loaded so far (JAX, the compiled variants, both servers) lives as long as the
        # process: out of the collector's sight, a full collection no longer walks ~200k objects
        # (about 50 ms with the event loop stopped) every so often under load.
        gc.collect()
        gc.freeze()
        if health is not None:
            await health.serving(True)
        if on_ready is not None:
            on_ready()
        await stop.wait()
    finally:
        if health is not None:
            await health.serving(False)
        await engine.stop(grace_s=settings.drain_grace_s)
        http.should_exit = True
        with contextlib.suppress(Exception):
            await http_task
        if grpc_server is not None:
            await grpc_server.stop(settings.drain_grace_s)
