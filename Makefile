# Two entry points for a fresh machine: `make demo` and `make test`. Both create .venv when it is missing.
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch, installed before the package so pip never resolves a CUDA build.
TORCH ?= torch==2.13.0
SCORER ?= human
STEPS ?=
BUDGET ?= 100
SEED ?= 0
PORT ?= 8000
PYTEST_ARGS ?=
# The suite runs on this many worker processes (pytest-xdist; each its own PostgreSQL cluster); 0: in one process.
# Three on a 2-core machine: many tests wait on subprocesses starting and servers answering; from a clean clone
# the tests took 11.7-12.6 min with three against 16.7 with two (two runs and one).
TEST_WORKERS ?= 3

.PHONY: demo test test-slow lint bench docs venv clean

venv: $(VENV)/.installed

# The library with every extra: web (the page), mujoco and classic-control (drawing those envs), atari (ALE games), studies (what
# experiments/ and benchmarks/ add: figures, progress bars; they run from this checkout and are not installed), dev (tests, lint).
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[web,dev,mujoco,classic-control,atari,studies]"
	touch $@

# Four-rooms PPO with the callback. SCORER=human (default) also serves the labelling page;
# SCORER=discrete|continuous|noisy|panel|stuck-is-bad runs headless with a simulated scorer (panel: three people).
demo: venv
	$(PY) -m experiments.demo --scorer $(SCORER) $(if $(STEPS),--steps $(STEPS)) --budget $(BUDGET) --seed $(SEED) --port $(PORT)

# The 20 slowest tests are listed at the end, so a CI log says where the suite's time goes. `make test` is
# the suite without the end-to-end tests marked slow; `make test-slow` runs those (the trainer killed at every
# crash point, 16 labellers under load, trainer and page as two processes, SAC on Hopper). .ci/run runs both.
test: venv
	$(PY) -m pytest -q -n $(TEST_WORKERS) --durations=20 -m "not slow" $(PYTEST_ARGS)

test-slow: venv
	$(PY) -m pytest -q -n $(TEST_WORKERS) --durations=20 -m slow $(PYTEST_ARGS)

lint: venv
	$(PY) -m ruff check rp_callback labeller webui experiments benchmarks tools tests
	$(PY) -m ruff format --check rp_callback labeller webui experiments benchmarks tools tests
	$(PY) -m mypy

bench: venv
	$(PY) -m benchmarks

# The generated pages, from the committed outputs and sources (nothing is run or measured); a test checks each.
docs: venv
	$(PY) -m experiments.results_md
	$(PY) -m benchmarks.report --write
	$(PY) -m tools.config_doc

clean:
	rm -rf $(VENV) runs .pytest_cache
