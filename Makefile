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
# The tests run on the allocator `broncho` uses (mimalloc preloaded, see broncho_jax/allocator.py).
test: $(BIN)/.installed
	$(BIN)/python -m broncho_jax.allocator $(BIN)/python -m pytest -q -m "not slow" --durations=15

test-all: $(BIN)/.installed
	$(BIN)/python -m broncho_jax.allocator $(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache
