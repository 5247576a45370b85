# safectrl: every target bootstraps .venv from constraints.txt when it is missing or stale.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.safectrl-stamp
export MUJOCO_GL ?= egl
# One thread per process for BLAS and torch: these machines have 2 cores, shared.
export OMP_NUM_THREADS ?= 1

.PHONY: venv demo scenes test test-all docs bench clean

$(STAMP): constraints.txt pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,docs,ray]'
	@touch $(STAMP)

venv: $(STAMP)

## make demo: the main job: every method on circumnavigation (demo profile, 3 seeds, learners that learn), then its report
demo: $(STAMP)
	$(BIN)/safectrl compare --profile demo --out demo_runs
	$(BIN)/safectrl report demo_runs
	@echo "demo report: $(CURDIR)/demo_runs/report.html (and report.md)"

## make scenes: each task rolled out with a random policy, and a picture of every scene
scenes: $(STAMP)
	$(BIN)/safectrl demo --out demo_out

## make test: ruff's check (under a second), then the test suite, slow tests excluded, the ten slowest listed
## (the suite measured 6:18-8:12 on 2 free cores, 18:59-19:27 beside two training processes)
test: $(STAMP)
	$(BIN)/ruff check safectrl tests scripts studies docs/examples
	$(BIN)/python -m pytest -n 2 -q --durations=10

## make test-all: every test, slow ones included, the ten slowest listed (no ruff check)
test-all: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q -m '' --durations=10

## make docs: the Sphinx site, examples executed, warnings as errors
docs: $(STAMP)
	$(BIN)/sphinx-build -W --keep-going -q -b html docs docs/_build/html
	@echo "docs: docs/_build/html/index.html"

## make bench: the benchmarks (results go to docs/benchmarks.md by hand, with the machine)
bench: $(STAMP)
	$(BIN)/safectrl bench env

clean:
	rm -rf docs/_build docs/auto_examples docs/gen_modules demo_out demo_runs
