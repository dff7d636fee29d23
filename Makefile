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
	$(MAKE) test-uml

# The lab tests again inside a User-Mode Linux guest, whose kernel has sch_netem (this
# host's has none): the netem engine only (the userspace engine ran on the host above).
# One slow CPU there: list the test files that need real netem (add yours).
UML_TESTS ?= tests/lab/test_lifecycle.py tests/lab/test_impairment.py \
  tests/lab/test_bad_input.py tests/lab/test_physical.py tests/lab/test_cli_lab.py \
  tests/unit/test_lab_netem.py tests/lab/test_run_lab.py
# NMPC_LAB_ROBOT=sim: the guest's one emulated CPU cannot keep the mock's 500 Hz (see
# tests/lab/test_run_lab.py); the closed loop there runs on the plant node's own robot.
test-uml: setup
	scripts/uml/run.sh -- env NMPC_TESTBED_ENGINE=netem NMPC_LAB_ROBOT=sim $(PY) -m pytest -q \
	  -p no:cacheprovider $(UML_TESTS)

lint: setup
	$(VENV)/bin/ruff check nmpc_testbed tests benchmarks

bench: setup
	$(PY) -m benchmarks

fuzz: setup
	NMPC_FUZZ_CASES=100000 $(PY) -m pytest -q -m fuzz tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache runs build *.egg-info
