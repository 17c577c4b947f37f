# safepred: `make run` sets up and runs the default job, `make test` sets up and runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
CONFIG ?= conf/donkey.yaml
export SDL_VIDEODRIVER ?= dummy

.PHONY: setup run test test-slow test-cluster test-all lint bench ui clean

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The pinned CPU torch must come first: an unpinned torch pulls a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	# donkeycar's own Tub class, for the Tub v2 interoperability tests (its other deps are not needed).
	$(BIN)/pip install -q --no-deps donkeycar==5.1.0 pyfiglet==1.0.4
	touch $@

setup: $(BIN)/.installed

run: setup
	$(BIN)/python -m safepred.fit --config $(CONFIG)

test: setup
	$(BIN)/python -m pytest -q

$(BIN)/.ray: $(BIN)/.installed
	# Ray, an optional extra, for the cluster tests among the slow ones (docs/cluster.md)
	$(BIN)/pip install -q -e ".[ray]"
	touch $@

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

test-cluster: setup $(BIN)/.ray  # the Ray executor's tests (they skip without Ray)
	$(BIN)/python -m pytest -q -m slow tests/test_cluster.py

test-all: setup
	$(BIN)/python -m pytest -q -m ""

lint: setup
	$(BIN)/ruff check safepred tests benchmarks

bench: setup
	$(BIN)/python benchmarks/collect.py
	$(BIN)/python benchmarks/train_overhead.py
	$(BIN)/python benchmarks/calibration.py
	$(BIN)/python benchmarks/scoring.py
	$(BIN)/python benchmarks/monitor.py
	$(BIN)/python benchmarks/conformal_synthetic.py

clean:
	rm -rf $(VENV) data mlruns

ui: setup
	$(BIN)/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --default-artifact-root ./mlruns/artifacts --port 5000
