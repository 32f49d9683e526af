# The two set-up commands of the README: `make demo` and `make test`.
# Each creates/refreshes .venv and installs the project into it.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv demo test test-fast acceptance bench lint clean compose-test

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/swarm demo --out runs/demo --overwrite

# Three lanes side by side (scripts/test_lanes.py): the real-time multi-process tests split by
# file into two, and the lockstep ones (under nice: load only slows them) followed by the ~490
# one-process tests. The first lane prints as it goes, the others when done; any failure fails.
test: $(STAMP)
	$(BIN)/python -m ruff check .
	$(BIN)/python scripts/test_lanes.py

# The whole-run accuracy tests with the raw steady-state maximum held to < 0.05 m too, stalls of
# the machine included (make test leaves the 0.5 s after each stall out): for a quiet machine.
acceptance: $(STAMP)
	SWARM_STRICT=1 $(BIN)/python -m pytest -q tests/test_agent.py tests/test_launcher.py

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/swarm bench quick

# docker-compose.yml for real under podman (installs podman when missing, builds the images,
# flies the paper square in containers, always `down`): exit 0 only when the fleet converged.
compose-test: $(STAMP)
	$(BIN)/python scripts/compose_test.py

lint: $(STAMP)
	$(BIN)/python -m ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
