"""Fixtures many test modules share: a planner with the small test buckets, a running service.

Both are module-scoped: a module that compiles variants (or counts compilations) never sees what
another module compiled (the persistent compilation cache below only makes compiling
faster). A module that needs other settings defines its own fixture of the same
name, which takes precedence.

`make test` runs the suite in two parts: most of it on two workers (pytest-xdist, a module's
tests together on one worker, so its fixtures are built once), then the tests that time how
promptly something happens (`serial`, below) alone, so that no other worker's compilations can
delay what they time.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import jax
import pytest

from trajgen.engine.planner import Planner

from tests.transports.harness import TEST_BUCKETS, ServiceThread, make_settings

# Tests (node-id prefixes) that assert deadlines, overload, drain or latency on the wall clock.
SERIAL_TESTS = (
    "tests/reliability/test_overload.py",
    "tests/reliability/test_soak.py",
    "tests/reliability/test_storm.py",
    "tests/reliability/test_slow_clients.py",
    "tests/reliability/test_faults.py::test_sigterm_under_load",
    "tests/engine/test_batcher.py",
    "tests/engine/test_compiled.py",  # runs the batcher's tests on its Python source
    "tests/clients/test_python_client.py",
    "tests/transports/test_serve.py",
)


def pytest_configure(config: pytest.Config) -> None:
    """A persistent JAX compilation cache for this test process (each xdist worker its own):
    the modules' planners compile the same variants again, and then load them from here."""
    if os.environ.get("TRAJGEN_TEST_COMPILE_CACHE", "1") == "0":
        return
    path = tempfile.mkdtemp(prefix="trajgen-test-jax-cache-")
    config.add_cleanup(lambda: shutil.rmtree(path, ignore_errors=True))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.nodeid.startswith(SERIAL_TESTS):
            item.add_marker(pytest.mark.serial)


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner.load(buckets=TEST_BUCKETS)


@pytest.fixture(scope="module")
def service(planner: Planner):
    """REST and gRPC on free loopback ports, default test settings, ready."""
    running = ServiceThread(make_settings(), planner).start()
    running.wait_ready()
    yield running
    running.stop()
