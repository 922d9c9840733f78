"""Faults: a broken model file, an unusable compile cache or a port in use stop `trajgen serve`
before it serves anything (one clear line, non-zero exit, no port left bound); an exception
inside a batch fails that batch only; SIGTERM under load over both transports loses no accepted
request (every one is answered, counted on both sides)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from trajgen.engine.planner import Planner, Variant
from trajgen.errors import StartupError
from trajgen.model.artifact import MODEL_FILE, WEIGHTS_FILE, bundled_model_dir
from trajgen.transports.service import run_service

from ..transports.harness import (
    TEST_BUCKETS,
    TEST_VARIANT,
    ServiceThread,
    make_settings,
)
from . import load

pytestmark = pytest.mark.timeout(180)

TRAJGEN = [sys.executable, "-m", "trajgen", "serve", "--host", "127.0.0.1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _serve_fails(*flags: str, timeout_s: float = 60) -> tuple[str, int, int]:
    """Run `trajgen serve FLAGS` on two free ports; it must exit by itself, non-zero, before
    listening. Returns (its one trajgen line, http port, grpc port)."""
    http_port, grpc_port = _free_port(), _free_port()
    out = subprocess.run([*TRAJGEN, "--http-port", str(http_port), "--grpc-port", str(grpc_port),
                          *flags], capture_output=True, text=True, timeout=timeout_s)
    assert out.returncode != 0, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    assert "REST on" not in out.stderr and "ready" not in out.stderr, out.stderr
    ours = [line for line in out.stderr.splitlines() if line.startswith("trajgen serve:")]
    assert len(ours) == 1 and ours[0].startswith("trajgen serve: error: "), out.stderr
    return ours[0], http_port, grpc_port


# ------------------------------------------------------------------------------------ model files

def _copy_model(tmp_path: Path) -> Path:
    target = tmp_path / "model"
    shutil.copytree(bundled_model_dir(), target)
    return target


def _truncate(model: Path) -> None:
    weights = model / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:1000])


def _corrupt_consistently(model: Path) -> None:
    """Garbage weights whose sha256 model.json records: only the format check can catch it."""
    garbage = os.urandom(4096)
    (model / WEIGHTS_FILE).write_bytes(garbage)
    description = json.loads((model / MODEL_FILE).read_text())
    description["weights_sha256"] = hashlib.sha256(garbage).hexdigest()
    (model / MODEL_FILE).write_text(json.dumps(description))


MODEL_FAULTS = {
    "missing directory": (lambda m: shutil.rmtree(m), "model directory does not exist"),
    "missing weights": (lambda m: (m / WEIGHTS_FILE).unlink(), "file is missing"),
    "missing model.json": (lambda m: (m / MODEL_FILE).unlink(), "file is missing"),
    "truncated weights": (_truncate, "sha256"),
    "corrupt weights": (_corrupt_consistently, "not a readable safetensors file"),
    "model.json not JSON": (lambda m: (m / MODEL_FILE).write_text('{"format": '), "not valid JSON"),
    "model.json empty": (lambda m: (m / MODEL_FILE).write_bytes(b""), "not valid JSON"),
}


@pytest.mark.parametrize("fault", list(MODEL_FAULTS))
def test_broken_model_file_stops_start_up_with_one_line(tmp_path, fault):
    damage, message = MODEL_FAULTS[fault]
    model = _copy_model(tmp_path)
    damage(model)
    line, http_port, grpc_port = _serve_fails("--model", str(model))
    assert message in line and str(model) in line, line
    assert _is_free(http_port) and _is_free(grpc_port)


# ------------------------------------------------------------------------------------ compile cache

def _unwritable_cases(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    world = tmp_path / "world-writable"
    world.mkdir()
    world.chmod(0o777)
    cases = {"under a file": (a_file / "cache", "not writable"),
             "is a file": (a_file, "not"),
             "world-writable": (world, "writable by every user"),
             "read-only filesystem": (Path("/proc/trajgen-cache"), "not writable")}
    if os.geteuid() != 0:  # root writes through permission bits
        locked = tmp_path / "read-only"
        locked.mkdir()
        locked.chmod(0o500)
        cases["no write permission"] = (locked, "not writable")
    return cases


def test_unusable_compile_cache_stops_start_up_with_one_line(tmp_path):
    for name, (path, message) in _unwritable_cases(tmp_path).items():
        line, http_port, grpc_port = _serve_fails("--compile-cache-dir", str(path))
        assert "compile cache" in line and message in line, (name, line)
        assert _is_free(http_port) and _is_free(grpc_port), name


# ------------------------------------------------------------------------------------ ports

def test_rest_port_in_use_stops_start_up(tmp_path):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        grpc_port = _free_port()
        out = subprocess.run([*TRAJGEN, "--http-port", str(taken), "--grpc-port", str(grpc_port)],
                             capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last == f"trajgen serve: error: REST cannot listen on 127.0.0.1:{taken}: " \
                   "Address already in use", out.stderr
    assert _is_free(grpc_port)


@pytest.mark.parametrize("holder", ["plain socket", "gRPC server (SO_REUSEPORT)"])
def test_grpc_port_in_use_stops_start_up(holder):
    if holder == "plain socket":
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        taken, release = sock.getsockname()[1], sock.close
    else:  # gRPC's default SO_REUSEPORT would let a second server share the port silently
        server = grpc.server(__import__("concurrent.futures").futures.ThreadPoolExecutor(1))
        taken = server.add_insecure_port("127.0.0.1:0")
        server.start()
        release = lambda: server.stop(0)
    try:
        http_port = _free_port()
        out = subprocess.run([*TRAJGEN, "--http-port", str(http_port), "--grpc-port", str(taken)],
                             capture_output=True, text=True, timeout=60)
    finally:
        release()
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith(
        f"trajgen serve: error: gRPC cannot listen on 127.0.0.1:{taken}"), out.stderr
    assert _is_free(http_port)


def test_run_service_leaves_no_port_bound_when_the_other_is_taken(small_planner):
    # In one process (as the tests run it): the REST port must be released at once.
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        http_port = _free_port()
        settings = make_settings(http={"port": http_port}, grpc={"port": taken})
        with pytest.raises(StartupError, match="gRPC cannot listen"):
            asyncio.run(run_service(settings, small_planner, stop=asyncio.Event(),
                                    warmup_variants=(TEST_VARIANT,)))
        assert _is_free(http_port)


# ------------------------------------------------------------------------------------ a failing batch

POISON_X = 7.125  # a goal row with this x makes the (wrapped) device raise
# One variant per transport's poisoned request: rows of one variant may share a batch, and the
# test counts one failed batch for each.
POISON_VARIANTS = {"rest": Variant(num_samples=0), "grpc": Variant(num_samples=2)}


@pytest.fixture(scope="module")
def poisoned():
    """A service whose device raises on any batch holding a POISON_X row (a bug in one batch)."""
    planner = Planner.load(buckets=TEST_BUCKETS)
    real = planner.run_bucket

    def run_bucket(goals, variant):
        if np.any(goals[:, 0] == np.float32(POISON_X)):
            raise RuntimeError("secret internal detail: injected fault")
        return real(goals, variant)

    planner.run_bucket = run_bucket  # instance attribute: what the engine calls
    running = ServiceThread(make_settings(batcher={"max_delay_s": 0.002}), planner,
                            warmup_variants=(TEST_VARIANT, *POISON_VARIANTS.values())).start()
    running.wait_ready()
    yield running
    running.stop()


def test_exception_in_a_batch_fails_that_batch_only(poisoned):
    good = load.goal_rows(4)
    bad = np.array([[POISON_X, 0.5, 0.1, 0.0, 0.0]])

    async def storm():
        pool = load.HttpPool(poisoned.ports.http)
        channel = load.grpc_channel(poisoned.grpc_target)
        ok_rest = load.rest_caller(pool, load.post_json(
            load.GENERATE_PATH, load.rest_body(good, num_samples=8)))
        ok_grpc = load.grpc_caller(channel, load.grpc_request(good, num_samples=8)
                                   .SerializeToString())
        bad_rest = load.rest_caller(pool, load.post_json(load.GENERATE_PATH, load.rest_body(
            bad, num_samples=POISON_VARIANTS["rest"].num_samples)))
        bad_grpc = load.grpc_caller(channel, load.grpc_request(
            bad, num_samples=POISON_VARIANTS["grpc"].num_samples).SerializeToString())
        calls = [ok_rest, ok_grpc] * 30
        calls[10:10] = [bad_rest, bad_grpc]
        try:
            return await asyncio.gather(*(c() for c in calls))
        finally:
            await pool.close()
            await channel.close()

    before = poisoned.engine.batcher.stats()
    outcomes = asyncio.run(storm())
    after = poisoned.engine.batcher.stats()
    failed = [o for o in outcomes if o.code not in ("200", "OK")]
    assert sorted(o.code for o in failed) == ["500", "INTERNAL"], failed
    for o in failed:  # a bug is reported as one, without its internals
        assert o.detail == "internal error", o
    assert after.failed_batches - before.failed_batches == 2  # REST's and gRPC's poison batch
    assert after.batches > before.batches
    load.report("exception inside a batch", offered="60 good + 2 poisoned requests at once",
                codes=load.count_codes(outcomes), failed_batches=after.failed_batches
                - before.failed_batches)
    assert httpx.get(poisoned.url + "/healthz").json()["alive"]
    again = httpx.post(poisoned.url + load.GENERATE_PATH, json=load.rest_body(good, num_samples=0))
    assert again.status_code == 200  # the variant whose batch failed still works


# ------------------------------------------------------------------------------------ SIGTERM

DRAIN_LINE = r"drained, exiting \((\d+) requests answered OK, (\d+) accepted requests dropped\)"


def _classify(outcome: load.Outcome) -> str:
    """ok, refused (never accepted: not ready / draining / connection refused), or lost.

    The client cannot tell "refused" from "accepted, then lost" for a connection error or a
    CANCELLED call; the server's own counts can, and the test checks them: an accepted request
    the drain failed is counted as dropped, and one answered OK but lost on the way out makes
    the server's OK count exceed the clients'.
    """
    if outcome.code in ("200", "OK"):
        return "ok"
    if outcome.code in ("503", "UNAVAILABLE") and "stopped before" not in outcome.detail:
        return "refused"  # readiness off, or the listener closed
    if outcome.code.startswith("conn:"):
        return "refused"  # the connection was refused or closed before the request was read
    if outcome.code == "CANCELLED":
        return "refused"  # a call arriving while the gRPC server shuts down
    return "lost"


async def _load_until_gone(http_port: int, grpc_target: str, *, sigterm, workers: int):
    goals = load.goal_rows(16, seed=3)
    rest_raw = load.post_json(load.GENERATE_PATH, load.rest_body(goals, timeout_ms=30_000))
    grpc_raw = load.grpc_request(goals, timeout_ms=30_000).SerializeToString()
    outcomes: list[load.Outcome] = []
    gone = asyncio.Event()

    async def worker(call):
        refused_in_a_row = 0
        while refused_in_a_row < 20 and not gone.is_set():
            outcome = await call()
            outcomes.append(outcome)
            refused_in_a_row = refused_in_a_row + 1 if _classify(outcome) == "refused" else 0
            if refused_in_a_row:
                await asyncio.sleep(0.01)

    pools = [load.HttpPool(http_port) for _ in range(workers)]
    channels = [load.grpc_channel(grpc_target) for _ in range(workers)]
    tasks = [asyncio.ensure_future(worker(load.rest_caller(p, rest_raw))) for p in pools]
    tasks += [asyncio.ensure_future(worker(load.grpc_caller(c, grpc_raw))) for c in channels]
    await asyncio.sleep(2.0)  # under load
    assert len(outcomes) > 10 and all(o.code in ("200", "OK") for o in outcomes), outcomes[:5]
    sigterm()
    done, _ = await asyncio.wait(tasks, timeout=60)
    gone.set()
    assert len(done) == len(tasks), "clients still running a minute after SIGTERM"
    for c in channels:
        await c.close()
    return outcomes


def test_sigterm_under_load_answers_every_accepted_request(tmp_path):
    cache = tmp_path / "compile-cache"
    process = subprocess.Popen(
        [*TRAJGEN, "--http-port", "0", "--grpc-port", "0", "--max-delay-s", "0.02",
         "--drain-grace-s", "30", "--compile-cache-dir", str(cache)],
        stderr=subprocess.PIPE, text=True)
    try:
        ports = None
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            line = process.stderr.readline()
            assert line, "trajgen serve exited during start-up"
            match = re.search(r"http://127\.0\.0\.1:(\d+), gRPC on 127\.0\.0\.1:(\d+)", line)
            ports = ports or (match and match.groups())
            if "ready" in line:
                break
        assert ports, "no ports line"
        outcomes = asyncio.run(_load_until_gone(
            int(ports[0]), f"127.0.0.1:{ports[1]}", workers=6,
            sigterm=lambda: process.send_signal(signal.SIGTERM)))
        assert process.wait(60) == 0
        tail = process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    kinds = {}
    for o in outcomes:
        kinds.setdefault(_classify(o), []).append(o)
    assert not kinds.get("lost"), load.count_codes(kinds["lost"])
    client_ok = len(kinds.get("ok", []))
    answered, dropped = map(int, re.search(DRAIN_LINE, tail).groups())
    assert dropped == 0
    # Every request the server answered OK reached its client: nothing accepted was lost on the
    # way out either (refused requests were never accepted: readiness was already off).
    assert answered == client_ok, (answered, client_ok, load.count_codes(outcomes))
    assert {o.transport for o in kinds["ok"]} == {"rest", "grpc"}
    assert any(cache.iterdir()), "the compile cache stayed empty"
    ok = [o.latency_s for o in kinds["ok"]]
    load.report("SIGTERM under load", offered="6 REST + 6 gRPC closed-loop clients, 16 goals "
                "per request; SIGTERM after 2 s", sent=len(outcomes), accepted=answered,
                answered=client_ok, dropped=dropped, codes=load.count_codes(outcomes),
                ok_p50_ms=load.percentile_ms(ok, 50), ok_p99_ms=load.percentile_ms(ok, 99))
