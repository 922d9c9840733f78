"""clients/node against the real service: `node --test` in clients/node, with the servers' targets.

Two services on loopback (one planner): auth off (TRAJGEN_GRPC_TARGET) and auth on
(TRAJGEN_GRPC_AUTH_TARGET + TRAJGEN_API_TOKEN). `npm ci` runs first when clients/node/node_modules
is missing or older than package-lock.json (it needs the npm registry once); skipped when node or
npm is not on PATH.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from trajgen.engine.planner import Planner

from tests.transports.harness import TEST_BUCKETS, TEST_VARIANT, ServiceThread, make_settings

pytestmark = pytest.mark.timeout(420)

NODE_DIR = Path(__file__).resolve().parents[2] / "clients" / "node"
TOKEN = "node-client-token"
NODE, NPM = shutil.which("node"), shutil.which("npm")


def _node_major() -> int:
    out = subprocess.run([NODE, "--version"], capture_output=True, text=True, timeout=30).stdout
    return int(out.strip().lstrip("v").split(".")[0])


if NODE is None or NPM is None:
    pytest.skip("node and npm are needed for the Node client test (not on PATH)",
                allow_module_level=True)
if _node_major() < 18:
    pytest.skip("the Node client test needs node >= 18 (node:test)", allow_module_level=True)


def _npm_ci() -> None:
    """`npm ci` unless node_modules is current with package-lock.json."""
    marker = NODE_DIR / "node_modules" / ".package-lock.json"
    lock = NODE_DIR / "package-lock.json"
    if marker.exists() and marker.stat().st_mtime >= lock.stat().st_mtime:
        return
    done = subprocess.run([NPM, "ci", "--no-audit", "--no-fund", "--ignore-scripts"],
                          cwd=NODE_DIR, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"npm ci failed:\n{done.stdout}\n{done.stderr}"


@pytest.fixture(scope="module")
def services():
    _npm_ci()
    planner = Planner.load(buckets=TEST_BUCKETS)
    plain = ServiceThread(make_settings(), planner).start()
    try:
        auth = ServiceThread(make_settings(api_token=TOKEN), planner).start()
    except BaseException:
        plain.stop()
        raise
    try:
        plain.wait_ready()
        auth.wait_ready()
        yield plain, auth
    finally:
        auth.stop()
        plain.stop()


def test_node_client_against_the_real_server(services):
    plain, auth = services
    env = {**os.environ, "TRAJGEN_GRPC_TARGET": plain.grpc_target,
           "TRAJGEN_GRPC_AUTH_TARGET": auth.grpc_target, "TRAJGEN_API_TOKEN": TOKEN,
           "TRAJGEN_TEST_NUM_SAMPLES": str(TEST_VARIANT.num_samples), "NO_COLOR": "1"}
    env.pop("TRAJGEN_PROTO_PATH", None)  # the repository's contract
    done = subprocess.run([NODE, "--test", "--test-reporter=tap", "test/"], cwd=NODE_DIR,
                          env=env, capture_output=True, text=True, timeout=240)
    output = done.stdout + done.stderr
    assert done.returncode == 0, f"node --test failed (exit {done.returncode}):\n{output}"
    assert "# fail 0" in output, output
    assert "# SKIP" not in output, f"a Node test or suite skipped:\n{output}"


def test_node_example_runs(services):
    plain, _ = services
    env = {**os.environ, "TRAJGEN_GRPC_TARGET": plain.grpc_target}
    env.pop("TRAJGEN_API_TOKEN", None)
    env.pop("TRAJGEN_PROTO_PATH", None)
    done = subprocess.run([NODE, "example.js"], cwd=NODE_DIR, env=env, capture_output=True,
                          text=True, timeout=120)
    output = done.stdout + done.stderr
    assert done.returncode == 0, f"node example.js failed (exit {done.returncode}):\n{output}"
    assert "goal 1: kappa0=" in output
    assert "rejected: INVALID_ARGUMENT field goals[0].theta" in output
