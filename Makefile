# One command each: `make demo` sets everything up and runs the main job; `make test` sets
# everything up and runs the tests. Both create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: setup test demo results bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/bslam demo

# The committed Monte Carlo results (docs/results.md): 50 runs per scenario, 20-35 min on 2 cores.
results: $(STAMP)
	$(BIN)/bslam eval --runs 50 --scenarios webmap,densemap --out docs

clean:
	rm -rf $(VENV) out .pytest_cache
