# vipra-jax: every target runs inside .venv (make setup creates it).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# MJX on CPU deadlocks for batches of >= 128 worlds without this (reference/sim_notes.md §3.2).
export XLA_FLAGS ?= --xla_cpu_enable_concurrency_optimized_scheduler=false

.PHONY: setup test lint clean

setup: ## create .venv and install the package with dev tools
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'

test: ## the test suite (tiny configs, CPU)
	$(PY) -m pytest -q

lint: ## ruff
	$(VENV)/bin/ruff check vipra_jax stages tests
	$(VENV)/bin/ruff format --check vipra_jax stages tests

clean: ## remove the local artifact store's contents (keeps artifacts/README.md) and caches
	find artifacts -mindepth 1 -not -name README.md -exec rm -rf {} + 2>/dev/null || true
	rm -rf .pytest_cache .ruff_cache .hypothesis
