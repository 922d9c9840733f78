"""clients/cpp against the real service: build the CMake example, run it, check what it prints.

Needs cmake, a C++ compiler and Debian's gRPC C++ packages (libgrpc++-dev, libprotobuf-dev,
protobuf-compiler, protobuf-compiler-grpc); skipped with the reason when any is missing. The build
goes to build/cpp-client (incremental after the first, about 20 s on 2 cores).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest


from tests.transports.harness import TEST_VARIANT, ServiceThread, make_settings

pytestmark = pytest.mark.timeout(600)

ROOT = Path(__file__).resolve().parents[2]
SOURCE = ROOT / "clients" / "cpp"
BUILD = ROOT / "build" / "cpp-client"
TOKEN = "cpp-client-token"
S = TEST_VARIANT.num_samples


def _missing() -> str | None:
    for tool in ("cmake", "protoc", "grpc_cpp_plugin"):
        if shutil.which(tool) is None:
            return f"{tool} is not on PATH"
    if not any(shutil.which(cxx) for cxx in ("c++", "g++", "clang++")):
        return "no C++ compiler on PATH"
    headers = [Path("/usr/include/grpcpp/grpcpp.h"), Path("/usr/local/include/grpcpp/grpcpp.h")]
    if not any(h.exists() for h in headers):
        pkg = shutil.which("pkg-config")
        if pkg is None or subprocess.run([pkg, "--exists", "grpc++"]).returncode != 0:
            return "the gRPC C++ headers (grpcpp/grpcpp.h) are not installed"
    return None


MISSING = _missing()
if MISSING:
    pytest.skip(f"C++ client: {MISSING} (apt-get install -y cmake g++ libgrpc++-dev "
                "libprotobuf-dev protobuf-compiler protobuf-compiler-grpc)",
                allow_module_level=True)


def _run(cmd, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kwargs)


@pytest.fixture(scope="module")
def binary() -> Path:
    configure = _run(["cmake", "-S", str(SOURCE), "-B", str(BUILD)], timeout=300)
    assert configure.returncode == 0, (f"cmake configure failed:\n{configure.stdout}\n"
                                       f"{configure.stderr}")
    build = _run(["cmake", "--build", str(BUILD), "-j2"], timeout=580)
    assert build.returncode == 0, f"cmake build failed:\n{build.stdout}\n{build.stderr}"
    return BUILD / "trajgen_client"


def _client(binary, target, *args, token=None):
    env = {k: v for k, v in os.environ.items()
           if k not in ("TRAJGEN_API_TOKEN", "TRAJGEN_GRPC_TARGET")}
    if token:
        env["TRAJGEN_API_TOKEN"] = token
    return _run([str(binary), "--target", target, *map(str, args)], env=env, timeout=120)


def _values(output: str, label: str) -> dict[str, float]:
    line = next(ln for ln in output.splitlines() if ln.startswith(label + " "))
    return {k: float(v) for k, v in re.findall(r"(\w+)=(\S+)", line)}


def test_generate_prints_the_planners_trajectory(binary, service, planner):
    goal = [5.0, 1.0, 0.2, 0.1, 0.0]
    done = _client(binary, service.grpc_target, "--samples", S, *goal)
    assert done.returncode == 0, done.stdout + done.stderr
    expected = planner.generate(np.array([goal]), num_samples=S)
    params = _values(done.stdout, "params")
    np.testing.assert_allclose(
        [params[k] for k in ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length_m")],
        expected.params[0], rtol=1e-5, atol=1e-5)
    end = _values(done.stdout, "states 8 end")
    error = _values(done.stdout, "endpoint_error")
    for k, g in (("x_m", goal[0]), ("y_m", goal[1]), ("theta_rad", goal[2])):
        assert abs(end[k] - g) <= error[k] + 1e-5
    flags = _values(done.stdout, "flags")
    assert flags["converged"] == float(bool(expected.converged[0]))
    assert flags["in_domain"] == float(bool(expected.in_domain[0]))

    end_as_columns = end
    done = _client(binary, service.grpc_target, "--samples", S, "--float32", *goal)
    assert done.returncode == 0, done.stdout + done.stderr
    np.testing.assert_allclose(list(_values(done.stdout, "states 8 end").values()),
                               list(end_as_columns.values()), rtol=1e-6, atol=1e-6)

    # The goal as a Goal message instead of goals_float64_le (the default): the same plan.
    done = _client(binary, service.grpc_target, "--samples", S, "--goal-messages", *goal)
    assert done.returncode == 0, done.stdout + done.stderr
    assert _values(done.stdout, "params") == params
    assert _values(done.stdout, "states 8 end") == end_as_columns


def test_invalid_goal_prints_the_status_and_field(binary, service):
    for encoding in ((), ("--goal-messages",)):  # packed (the default) and as a Goal message
        done = _client(binary, service.grpc_target, "--samples", S, *encoding, 5, 0, 4)
        assert done.returncode == 1, done.stdout + done.stderr
        assert "error INVALID_ARGUMENT" in done.stderr
        assert "trajgen-field: goals[0].theta" in done.stderr
    assert _client(binary, service.grpc_target, 1, 2).returncode == 2  # usage


def test_bearer_token(binary, planner):
    running = ServiceThread(make_settings(api_token=TOKEN), planner).start()
    try:
        running.wait_ready()
        denied = _client(binary, running.grpc_target, "--samples", S, 5, 1, 0.2)
        assert denied.returncode == 1 and "error UNAUTHENTICATED" in denied.stderr, denied.stderr
        wrong = _client(binary, running.grpc_target, "--samples", S, 5, 1, 0.2, token="wrong")
        assert wrong.returncode == 1 and "UNAUTHENTICATED" in wrong.stderr
        served = _client(binary, running.grpc_target, "--samples", S, 5, 1, 0.2, token=TOKEN)
        assert served.returncode == 0, served.stderr
        assert "params kappa0=" in served.stdout
    finally:
        running.stop()
