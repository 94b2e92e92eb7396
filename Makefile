# quorumstereo: `make demo` then `make test` on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench how-good env clean clean-cache

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(BIN)/quorumstereo demo --out demo-output

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/quorumstereo bench --json docs/bench.json --markdown docs/bench.md

# regenerates docs/how-good.md and the README's "How good is it" section (a few minutes)
how-good: $(STAMP)
	$(BIN)/quorumstereo eval --how-good --workers 2 --readme README.md

# numba's compiled functions (a kernel edited in one file leaves stale callers in another)
clean-cache:
	rm -f src/quorumstereo/__pycache__/*.nbi src/quorumstereo/__pycache__/*.nbc

clean: clean-cache
	rm -rf $(VENV) demo-output .pytest_cache
