# One command each: `make demo` sets everything up and runs the main job; `make test` sets
# everything up and runs the tests. Both create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: setup test lint demo results results-all bench clean fuzz soak golden

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The layers (import contracts in pyproject.toml) and the types of service/ and drivers/.
lint: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/mypy

demo: $(STAMP)
	$(BIN)/bslam demo

# The committed Monte Carlo results (docs/results.md, results.json, figures/): the ten bearing-only
# scenarios, 30 runs each, the default filter against itself marginalizing what it cannot pair
# and against inverse depth, the full smoother and the causal optimum every 20 s (about 30 min on
# 2 cores; docs/evaluation.md reads them). Runs are
# cached by job and code digest in out/eval-cache, so an interrupted run resumes.
RESULTS_SCENARIOS := corridor,webmap_fast,webmap_slow,webmap_slow_sweep,webmap_range60,webmap_forward,densemap_range15,densemap,webmap,webmap_track
results: $(STAMP)
	$(BIN)/bslam eval --runs 30 --scenarios $(RESULTS_SCENARIOS) --initializers constrained,constrained+unpaired=marginalize,inverse-depth \
	  --jacobians fej --causal-spacing 20 --jobs 2 --cache out/eval-cache --out docs

# Everything: every shipped scenario (the sensor ones too), all eight filter variants, the causal
# optimum every 10 s: hours on 2 cores, not committed.
results-all: $(STAMP)
	$(BIN)/bslam eval --runs 30 --scenarios all --jobs 2 --cache out/eval-cache --out out/results-all

# Fuzz every decoder and the engine (docs/fuzz-results.md): 1e6 wire-decoder cases, 1e6 engine
# records, MAVLink, configuration, recordings, checkpoints, and atheris when it is installed.
fuzz: $(STAMP)
	$(BIN)/pip install --quiet 'atheris==2.3.0' || echo "atheris did not install: the seeded generator runs alone"
	$(BIN)/python bench/fuzz.py --wire 1000000 --engine 1000000 --atheris 1000000 --jobs 2 --md docs/fuzz-results.md --json out/fuzz/fuzz-results.json

# The long reliability soaks (docs/reliability.md): 100 kill -9 / --resume cycles of a real
# service, then 30 s of flood on a service fed at 10x real time. ~5 minutes.
soak: $(STAMP)
	mkdir -p out/soak
	$(BIN)/python bench/soak_checkpoint.py --cycles 100 --json docs/soak-checkpoint.json
	$(BIN)/python bench/soak_load.py --seconds 30 --out docs/soak-load.json

# The benchmark suite (docs/benchmarks.md, docs/benchmarks.json, docs/figures/bench_*.png): kernels
# against filterpy and the floors, the service through zenoh, latency, memory, accuracy per CPU
# second. ~10-15 minutes; LONG=600 gives the issue's 10-minute memory run (default 120 s).
LONG ?= 120
bench: $(STAMP)
	$(BIN)/python bench/benchmarks.py --long-seconds $(LONG)

# The golden replay summary (docs/recording.md): regenerate after an intended change to the numbers.
golden: $(STAMP)
	$(BIN)/bslam --log-level ERROR replay tests/data/golden-run.mcap --golden-out tests/data/golden-run.replay.json

clean:
	rm -rf $(VENV) out .pytest_cache
