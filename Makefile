# The README's two commands are `make demo` and `make test`; both run `setup` first, which is idempotent.
VENV ?= .venv
PY := $(VENV)/bin/python
export MS_SKIP_ASSET_DOWNLOAD_PROMPT ?= 1
export HF_HUB_OFFLINE ?= 1
ifeq ($(WANDB_API_KEY),)
export WANDB_MODE ?= offline
endif
RUN_DIR ?= runs/quickstart
CONFIG ?= configs/quickstart.yaml

.PHONY: setup demo test test-all lint typecheck

setup:
	@VENV=$(VENV) bash scripts/setup.sh

# The quickstart campaign on an embedded local Ray (rerun to resume; SET="rounds=3 collection.budget=800").
demo: setup
	$(VENV)/bin/tdagger campaign --config $(CONFIG) --run-dir $(RUN_DIR) $(foreach s,$(SET),--set $(s))

# The layers contract (pyproject.toml [tool.importlinter]) first, then the tests; the lerobot route is installed
# for them (scripts/setup.sh), so none of its tests are skipped. `test` is the fast tier (the tests not marked
# slow, a few minutes); `test-all` runs everything, prints the slowest tests and fails when a fast-tier test
# grew past 60 s (tests/conftest.py; CI has run 1.1-1.3x slower than this machine); CI (.ci/run) runs `test-all`.
# Two pytest-xdist workers (TEST_WORKERS=0: one process), test by test, the slow ones first (tests/conftest.py);
# a module whose fixtures are module-scoped is marked xdist_group and runs on one worker (--dist loadgroup).
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadgroup)
test test-all: export EXTRAS := dev,lerobot
test: setup
	$(VENV)/bin/lint-imports --no-cache
	WANDB_MODE=disabled $(PY) -m pytest -q -m "not slow" $(XDIST) --timeout=600 --durations=10 $(PYTEST_ARGS)

test-all: setup
	$(VENV)/bin/lint-imports --no-cache
	WANDB_MODE=disabled $(PY) -m pytest -q $(XDIST) --timeout=900 --durations=30 --fast-tier-limit=60 $(PYTEST_ARGS)

lint: setup
	$(PY) -m ruff check tdagger_dist tests benchmarks
	$(PY) -m ruff format --check tdagger_dist tests benchmarks

typecheck: setup
	$(PY) -m mypy tdagger_dist/core
