# mltfarm developer commands. `make demo` and `make test` work on a fresh machine.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-slow test-stress test-ci-extra test-netns test-netns-ci test-fuzz lint format typecheck bench bench-quick clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,reference]'
	touch $(STAMP)

venv: $(STAMP)

## Render the main job (door, with MLT) on the embedded local farm into out/.
demo: $(STAMP)
	$(VENV)/bin/mltfarm render door --integrator mmlt --mpp 64 -o out/door.exr

## The default test suite (about 10 minutes or less).
test: $(STAMP)
	$(VENV)/bin/pytest -q

## Statistical suites that take longer.
test-slow: $(STAMP)
	$(VENV)/bin/pytest -q -m slow

## Numerical stress suite.
test-stress: $(STAMP)
	$(VENV)/bin/pytest -q -m stress

## The bounded subset of slow/stress suites that CI runs.
test-ci-extra: $(STAMP)
	$(VENV)/bin/pytest -q -m "(slow or stress) and ci"

## The farm across hosts in network namespaces (root and iproute2): all, or CI's subset.
test-netns: $(STAMP)
	$(VENV)/bin/pytest -q -m netns tests/netns

test-netns-ci: $(STAMP)
	$(VENV)/bin/pytest -q -m "netns and ci" tests/netns

## A long schemathesis run against a real API (the default suite runs a bounded one);
## MLTFARM_FUZZ_LONG_EXAMPLES sets the examples per operation (300).
test-fuzz: $(STAMP)
	$(VENV)/bin/pytest -q -m fuzz tests/farm/test_fuzz_api.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

## mypy on the farm: services (not services/render yet), worker, api and mltfarm.
typecheck: $(STAMP)
	$(VENV)/bin/mypy services worker api mltfarm

## Benchmarks: `make bench` (full) or `make bench-quick` (about 5 minutes).
bench: $(STAMP)
	$(VENV)/bin/mltfarm bench --out docs/benchmarks/full

bench-quick: $(STAMP)
	$(VENV)/bin/mltfarm bench --quick --out out/bench-quick

clean:
	rm -rf out .pytest_cache
