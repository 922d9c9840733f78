"""Fixtures many test modules share: a planner with the small test buckets, a running service.

Both are module-scoped: a module that compiles variants (or counts compilations) never sees what
another module compiled. A module that needs other settings defines its own fixture of the same
name, which takes precedence.
"""

from __future__ import annotations

import pytest

from trajgen.engine.planner import Planner

from tests.transports.harness import TEST_BUCKETS, ServiceThread, make_settings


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
