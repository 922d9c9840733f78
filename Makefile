# trajgen: `make serve` runs the service, `make test` runs the whole suite.
# Every target installs into .venv on first use (python3 and make are all a fresh machine needs).

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install system-deps serve test test-clients bench bench-reliability lut model evaluate proto clean

# Debian packages some tests need: Chromium for the dashboard test (headless, through
# Playwright), and gRPC C++ for the C++ client example. As root on a Debian machine
# `make test` installs them once; elsewhere the tests that need them say so and skip.
SYSTEM_PACKAGES := chromium cmake g++ libgrpc++-dev libprotobuf-dev protobuf-compiler \
                   protobuf-compiler-grpc

$(STAMP): pyproject.toml setup.py service/trajgen/native/kernels.cc service/trajgen/engine/batcher.py \
          clients/python/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	$(PY) -m pip install --quiet -e 'clients/python[dev]'
	touch $(STAMP)

install: $(STAMP)

system-deps:
	@if [ -e /usr/bin/chromium ] && [ -e /usr/bin/grpc_cpp_plugin ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	    $(SYSTEM_PACKAGES) >/dev/null; } \
	  || echo "note: apt-get could not install $(SYSTEM_PACKAGES): the browser and C++ tests will skip"; \
	else echo "note: not root on Debian: install $(SYSTEM_PACKAGES) for the browser and C++ tests"; fi

serve: $(STAMP)
	$(VENV)/bin/trajgen serve

# Regenerate both committed copies of the gRPC code from protos/ (the server's and the Python
# client's; tests/transports/test_grpc.py and tests/clients/test_python_client.py check them).
proto: $(STAMP)
	$(PY) -m trajgen.transports.proto.generate
	$(PY) -m trajgen_client._proto.generate

# The suite in two parts (tests/conftest.py): most of it on TEST_WORKERS processes, a module on
# one of them; then, alone, the tests that time deadlines, overload and latency on the wall clock.
TEST_WORKERS ?= 2

test: system-deps $(STAMP)  # system-deps first: its g++ builds the native kernels (setup.py)
	$(PY) -m pytest -m 'not serial' -n $(TEST_WORKERS) --dist loadfile
	$(PY) -m pytest -m serial

# Only the client tests (Python, Node via npm ci, C++ via cmake).
test-clients: system-deps $(STAMP)
	$(PY) -m pytest tests/clients

# Every speed benchmark, each beside its baseline; each rewrites its section of docs/benchmarks.md.
bench: $(STAMP)
	$(PY) bench/bench_solver.py
	$(PY) bench/bench_planner.py
	$(PY) bench/bench_compiled.py
	$(PY) bench/bench_ratio.py
	$(PY) bench/bench_service.py
	$(PY) bench/bench_optimize.py

# Overload at 2x capacity and a 10-minute soak (docs/reliability.md).
bench-reliability: $(STAMP)
	$(PY) bench/bench_overload.py --write-docs
	$(PY) bench/bench_soak.py --write-docs

# The paper's full look-up table (about 4.0 M goals); resumable, progress on stderr.
lut: $(STAMP)
	$(VENV)/bin/trajgen lut -o data/lut-paper.npz --keep-parts

# The bundled model: train on the LUT with the default recipe, then evaluate it (docs/accuracy.md).
model: $(STAMP) data/lut-paper.npz
	$(VENV)/bin/trajgen train --lut data/lut-paper.npz -o service/trajgen/models/default --workdir artifacts/train
	$(VENV)/bin/trajgen evaluate --lut data/lut-paper.npz -o artifacts/evaluation

data/lut-paper.npz: | $(STAMP)
	$(VENV)/bin/trajgen lut -o data/lut-paper.npz

evaluate: $(STAMP)
	$(VENV)/bin/trajgen evaluate -o artifacts/evaluation

clean:
	rm -rf $(VENV) .pytest_cache build dist service/*.egg-info clients/node/node_modules
