# The two set-up commands of the README: `make demo` and `make test`.
# Each creates/refreshes .venv and installs the project into it.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv demo test test-fast acceptance bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/swarm demo --out runs/demo

test: $(STAMP)
	$(BIN)/python -m ruff check .
	$(BIN)/python -m pytest -q -m "not load_sensitive"

# The steady-state accuracy of whole distributed runs (< 0.05 m) depends on a machine that does
# not stall every process for hundreds of ms; run it on a quiet machine.
acceptance: $(STAMP)
	$(BIN)/python -m pytest -q -m load_sensitive

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/swarm bench quick

lint: $(STAMP)
	$(BIN)/python -m ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
