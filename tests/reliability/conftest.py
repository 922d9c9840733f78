"""Shared fixtures of the reliability tests: one small-bucket planner per session."""

from __future__ import annotations

import pytest

from trajgen.engine.planner import Planner

from tests.transports.harness import TEST_BUCKETS


@pytest.fixture(scope="session")
def small_planner() -> Planner:
    """The bundled model with the harness's small buckets (compiled variants are shared)."""
    return Planner.load(buckets=TEST_BUCKETS)
