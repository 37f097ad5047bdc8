PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-all demo lint format format-check check bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ''

demo: $(STAMP)
	$(BIN)/python -m stp3cli demo --out demo_out

SRC := stp3 stp3cli data_tools benchmarks tests

lint: $(STAMP)
	$(BIN)/ruff check $(SRC)

format: $(STAMP)
	$(BIN)/ruff format $(SRC)

format-check: $(STAMP)
	$(BIN)/ruff format --check $(SRC)

# what .ci/run runs: lint, formatting, tests
check: lint format-check test

bench: $(STAMP)
	$(BIN)/python benchmarks/data.py
	$(BIN)/python benchmarks/model.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
