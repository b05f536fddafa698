# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_OUT ?= runs/demo-$(shell date +%Y%m%d-%H%M%S)

.PHONY: demo test bench bench-smoke sysdeps venv clean-venv estimators

sysdeps:
	@bash scripts/sysdeps.sh

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade "pip>=24"
	$(PY) -m pip install -q -e ".[all,dev]"
	$(PY) -m codesign.extensions
	@touch $(STAMP)

venv: sysdeps $(STAMP)

# The suite is many small tensors: one OpenMP thread avoids spin-wait overhead (2-4x faster here). With one
# thread per test, test files run in parallel instead, one worker per core up to 4 (pytest-xdist, a file per
# worker so module fixtures stay shared); TEST_WORKERS=0 runs them in this process, one after another.
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 4 ] && n=4; echo $$n)
test: venv
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadfile tests

demo: venv
	$(VENV)/bin/codesign optimize scenes/default.toml --out $(DEMO_OUT)

bench: venv
	$(VENV)/bin/codesign bench --out benchmarks/results

# Every benchmark in its small mode, to the end (a check that they run, not figures to quote).
bench-smoke: venv
	$(VENV)/bin/codesign bench --quick --out runs/bench-smoke

estimators: venv
	$(PY) estimators/make_zoo.py

clean-venv:
	rm -rf $(VENV)
