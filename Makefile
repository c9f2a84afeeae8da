# The two commands of the README: `make demo` (set up, then run the whole pipeline on synthetic data) and
# `make test` (set up, then run the test suite). Everything else here serves those two.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO ?= demo
DATASETS ?= trajnetpp eth_ucy jta jrdb_pose nba h36m amass 3dpw
PYTEST_ARGS ?=

.PHONY: setup demo test lint docs bench clean

$(BIN)/.installed: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

setup: $(BIN)/.installed

demo: setup
	rm -rf $(DEMO)
	bash scripts/demo.sh $(BIN) $(DEMO) $(DATASETS)

test: setup
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

lint: setup
	$(BIN)/ruff check .
	$(BIN)/unihumotion docs --check

docs: setup
	$(BIN)/unihumotion docs

bench: setup
	$(BIN)/python bench/bench_convert.py

clean:
	rm -rf $(DEMO) .pytest_cache .ruff_cache
