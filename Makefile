# Two commands on a fresh machine: `make demo` and `make test` (`make test-all` for every test).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# make demo installs lowdim alone (its core dependencies, no test/ray/warp extras): a fresh clone
# runs the demo in minutes. The full install (make test and the rest) also satisfies the demo.
DEMO_STAMP := $(VENV)/.demo-stamp

.PHONY: demo study findings docs test test-slow test-jitter test-all coverage lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,ray,warp,docs]'
	touch $(STAMP) $(DEMO_STAMP)

$(DEMO_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $(DEMO_STAMP)

# lowdim demo = lowdim reproduce --preset demo, then the report's path and the one-line result
demo: $(DEMO_STAMP)
	$(BIN)/lowdim demo --out demo-output

# The 10-seed study (src/lowdim/experiment/presets/study.toml): each env in its own store under study-output/ (resumed
# where a pass was stopped), then its report, results.csv and manifest.json copied into
# docs/results/<env>/.
STUDY_ENVS ?= HalfCheetah Hopper Walker2d

study: $(STAMP)
	set -e; for env in $(STUDY_ENVS); do \
	  $(BIN)/lowdim reproduce --preset study --env $$env --out study-output/$$env; \
	  rm -rf docs/results/$$env.new; mkdir -p docs/results/$$env.new; \
	  cp study-output/$$env/report/* study-output/$$env/results.csv study-output/$$env/manifest.json \
	    docs/results/$$env.new/; \
	  if [ -d docs/results/$$env/policies ]; then mv docs/results/$$env/policies docs/results/$$env.new/; fi; \
	  rm -rf docs/results/$$env; mv docs/results/$$env.new docs/results/$$env; \
	done

# One pytest-xdist worker per core; tests go to whichever worker is free, except the modules
# with a costly module fixture, kept on one worker (tests/conftest.py, ONE_WORKER_MODULES).
TEST_ARGS := -q -n logical --dist loadgroup

# The fast tier: every test not marked slow, every module (at most two minutes on two cores).
test: $(STAMP)
	$(BIN)/python -m pytest $(TEST_ARGS) -m "not slow"

# The slow tier: real reproduce passes, long simulations, Ray clusters, MuJoCo Warp, a signal
# sent to the demo (tests marked slow).
test-slow: $(STAMP)
	$(BIN)/python -m pytest $(TEST_ARGS) -m slow

# The tests marked jitter (they simulate and read what was simulated) again, every initial state
# ~1e-12 off (tests/conftest.py): a test that fails here pins an outcome that rounding decides,
# and would fail on another CPU.
test-jitter: $(STAMP)
	$(BIN)/python -m pytest $(TEST_ARGS) -m jitter --fp-jitter --fp-jitter-pattern 0xA5A
	$(BIN)/python -m pytest $(TEST_ARGS) -m jitter --fp-jitter --fp-jitter-pattern 0x123

# Every test: the fast tier, the slow tier, then the jitter pass (.ci/run runs these three).
test-all: test test-slow test-jitter

# Line coverage of lowdim (coverage.py through pytest-cov; child processes too, not Ray's
# workers): of both tiers together, then of the fast tier alone.
COV_ARGS := --cov=lowdim --cov-report=term:skip-covered
coverage: $(STAMP)
	COVERAGE_FILE=.coverage.all $(BIN)/python -m pytest $(TEST_ARGS) $(COV_ARGS)
	COVERAGE_FILE=.coverage.fast $(BIN)/python -m pytest $(TEST_ARGS) -m "not slow" $(COV_ARGS)
	@echo "line coverage, both tiers: $$(COVERAGE_FILE=.coverage.all $(BIN)/python -m coverage report --format=total)%"
	@echo "line coverage, make test alone: $$(COVERAGE_FILE=.coverage.fast $(BIN)/python -m coverage report --format=total)%"

# The study's answer (docs/findings.md) from the committed stores under docs/results/.
findings: $(STAMP)
	$(BIN)/lowdim findings docs/results/HalfCheetah docs/results/Hopper docs/results/Walker2d \
	  --out docs/findings.md

# The documentation site (mkdocs.yml) into site/; --strict: a broken link or reference fails.
docs: $(STAMP)
	$(BIN)/python -c 'import mkdocs, material, mkdocstrings' 2>/dev/null || \
	  $(BIN)/python -m pip install --quiet -e '.[docs]'
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict --site-dir site

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) demo-output study-output build site src/*.egg-info .coverage*
