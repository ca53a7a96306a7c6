# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo study test test-jitter lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,ray,warp]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/lowdim reproduce --preset demo --out demo-output

# The 10-seed study (presets/study.toml): each env in its own store under study-output/ (resumed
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

test: $(STAMP)
	$(BIN)/python -m pytest $(TEST_ARGS)

# The simulation-level tests again, every initial state ~1e-12 off (tests/conftest.py): a test
# that fails here pins an outcome that rounding decides, and would fail on another CPU.
test-jitter: $(STAMP)
	$(BIN)/python -m pytest $(TEST_ARGS) -m simulation --fp-jitter --fp-jitter-pattern 0xA5A
	$(BIN)/python -m pytest $(TEST_ARGS) -m simulation --fp-jitter --fp-jitter-pattern 0x123

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) demo-output study-output build src/*.egg-info
