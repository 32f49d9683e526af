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

# Two lanes at once: the multi-process tests (-m slow: whole runs, one after the other as always)
# and beside them the ~460 others (one process each, a couple of CPU seconds at most), which
# added ~100 s at the end when they ran in the same lane; the machine idles half the time
# through the slow lane (waiting on real time). The fast lane's output follows the slow lane's.
test: $(STAMP)
	$(BIN)/python -m ruff check .
	@fast_log=$$(mktemp); \
	$(BIN)/python -m pytest -q -m "not slow" -p no:cacheprovider --durations=10 > $$fast_log 2>&1 & fast=$$!; \
	$(BIN)/python -m pytest -q -m slow --durations=60; slow_rc=$$?; \
	wait $$fast; fast_rc=$$?; \
	echo "--- the fast lane (pytest -m 'not slow'), run beside the slow one:"; cat $$fast_log; rm -f $$fast_log; \
	echo "make test: slow lane exit $$slow_rc, fast lane exit $$fast_rc"; \
	test $$slow_rc -eq 0 && test $$fast_rc -eq 0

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
