# vbi_twin — set-up, demo and tests. Everything installs into .venv from PyPI.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WARM := $(VENV)/.numba-warm

.PHONY: demo test test-fast lint bench clean install

$(STAMP): setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[ros,scale,test]'
	touch $(STAMP)

# Compile every numba kernel into the cache once, at install time, so no first run compiles
# (redone when a model source changes; the cache is keyed by the source files).
$(WARM): $(STAMP) $(wildcard vbi_twin/model/*.py)
	$(BIN)/python -m vbi_twin.warmup
	touch $(WARM)

install: $(WARM)

demo: $(WARM)
	$(BIN)/vbi-twin demo --out out/demo

# The unit tier: no DDS, no subprocess, no wall-clock assertion, nothing slow (test/conftest.py); about a minute.
test-fast: $(WARM)
	$(BIN)/python -m pytest -q -p no:cacheprovider -m fast

# ruff, the fast tier, then the rest (ROS, subprocess, timing, slow); each test runs once. pytest's exit code 5
# (no test selected, e.g. PYTEST_ADDOPTS='-k name' matching only fast tests) is not a failure of the second tier.
test: $(WARM)
	$(BIN)/ruff check vbi_twin test bench
	$(BIN)/python -m pytest -q -p no:cacheprovider -m fast
	$(BIN)/python -m pytest -q -p no:cacheprovider -m 'not fast' || [ $$? -eq 5 ]

bench: $(WARM)
	for b in bench/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build install log out *.egg-info
