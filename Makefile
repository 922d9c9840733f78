# trajgen: `make serve` runs the service, `make test` runs the whole suite.
# Every target installs into .venv on first use (python3 and make are all a fresh machine needs).

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install serve test bench lut model evaluate proto clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/trajgen serve

# Regenerate the committed gRPC code from protos/ (tests/transports/test_grpc.py checks it).
proto: $(STAMP)
	$(PY) -m trajgen.transports.proto.generate

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) bench/bench_solver.py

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
	rm -rf $(VENV) .pytest_cache build dist service/*.egg-info
