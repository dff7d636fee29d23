# Two commands on a fresh machine: `make demo` (the main job) and `make test` (the tests).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
NT := $(VENV)/bin/nmpc-testbed
OUT ?= runs/demo

.PHONY: setup demo test test-unit test-lab test-uml bench fuzz soak lint clean

setup:
	@bash scripts/bootstrap.sh

demo: setup
	$(NT) sim sine --controller mpc --out $(OUT)/sim-mpc
	$(NT) sim sine --controller pid --out $(OUT)/sim-pid
	$(NT) report $(OUT)/sim-mpc $(OUT)/sim-pid

test: setup lint
	$(PY) -m pytest -q tests

lint: setup
	$(VENV)/bin/ruff check nmpc_testbed tests benchmarks

bench: setup
	$(PY) -m benchmarks

fuzz: setup
	NMPC_FUZZ_CASES=100000 $(PY) -m pytest -q -m fuzz tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache runs build *.egg-info
