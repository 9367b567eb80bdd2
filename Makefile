# Two commands do all the set-up: `make demo` and `make test` (both create .venv first).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint bench bench-paper bench-scale clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,lint]'
	touch $(STAMP)

demo: venv
	$(BIN)/python examples/demo.py --out build/demo

test: venv
	$(BIN)/python -m pytest -q

# ruff and mypy as configured in pyproject.toml ([tool.ruff], [tool.mypy]: the package abhm_cli).
lint: venv
	$(BIN)/ruff check abhm_cli
	$(BIN)/mypy

bench: venv
	$(BIN)/python benchmarks/intel_quality.py

# Long: see benchmarks/README.md for what each measures and how long it takes.
# Options for every script: make bench-paper BENCH_ARGS="--threads 1" (or "--quick").
BENCH_ARGS ?=

bench-paper: venv
	$(BIN)/python benchmarks/paper_exp1_aggregation.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/paper_exp2_placement.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/paper_fig8_hinges.py $(BENCH_ARGS)

bench-scale: venv
	$(BIN)/python benchmarks/scaling.py $(BENCH_ARGS)

clean:
	rm -rf build .pytest_cache
