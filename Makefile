# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Each creates the virtual environment (.venv) on first use and installs the project into it.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test test-all install clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[dev,runtime]"
	touch $@

install: $(BIN)/.installed

demo: $(BIN)/.installed
	$(BIN)/broncho demo

# CPU test suite (CI runs exactly this). Heavy tests are marked `slow` and run with `make test-all`.
# The tests run on the allocator `broncho` uses (mimalloc preloaded, see broncho_jax/allocator.py), in
# TEST_WORKERS processes (pytest-xdist), each taking whole files so that module fixtures are built once:
# XLA compiles are mostly single-threaded, so two workers on two cores took 1,488 s against 1,997 s in one.
TEST_WORKERS ?= 2
test: $(BIN)/.installed
	$(BIN)/python -m broncho_jax.allocator $(BIN)/python -m pytest -q -m "not slow" --durations=15 -n $(TEST_WORKERS) --dist loadfile

test-all: $(BIN)/.installed
	$(BIN)/python -m broncho_jax.allocator $(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache
