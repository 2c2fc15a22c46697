# bifrost: `make demo` demonstrates and replays a task on the simulated G1, `make test` runs the suite.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# Extras installed by `make setup` (CI tests the device SDKs: the grippers' and the PICO's).
EXTRAS ?= test,grippers,pico
export PYTHONUNBUFFERED := 1

.PHONY: setup model demo test typecheck lint bench clean

setup: $(VENV)/.installed model

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[$(EXTRAS)]'
	touch $@

model: $(VENV)/.installed
	$(PY) -m common.assets

demo: setup
	$(PY) -m deploy.demo $(DEMO_ARGS)

# The independent mcap reader (@mcap/core) and the Foxglove JSON schemas the tests check against,
# and pyright.
node_modules/.installed: package.json package-lock.json
	npm ci --no-audit --no-fund --silent
	touch $@

test: setup node_modules/.installed
	$(PY) -m pytest -q tests

# pyright in basic mode ([tool.pyright] in pyproject.toml) over the whole tree.
typecheck: setup node_modules/.installed
	node_modules/.bin/pyright

lint: typecheck
	$(VENV)/bin/ruff check .

# task_eval and policy_grounding need a trained policy: make bench CHECKPOINT=runs/pick_place/best.pt
POLICY_BENCHES := task_eval policy_grounding
bench: setup
	@for b in $(filter-out __init__ harness $(POLICY_BENCHES),$(basename $(notdir $(wildcard benchmarks/*.py)))); do \
		echo "== benchmarks.$$b"; $(PY) -m benchmarks.$$b || exit 1; done
	@for b in $(POLICY_BENCHES); do \
		if [ -n "$(CHECKPOINT)" ]; then echo "== benchmarks.$$b"; \
			$(PY) -m benchmarks.$$b --checkpoint $(CHECKPOINT) || exit 1; \
		else echo "== benchmarks.$$b skipped (make bench CHECKPOINT=path/to/best.pt)"; fi; done

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis node_modules
