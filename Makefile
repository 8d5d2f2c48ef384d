# Two entry points for a fresh machine; each creates its own virtual environment.
#   make demo  -- set up and run the main job (writes results under out/demo)
#   make test  -- set up and run the test suite
#   make docs  -- build the documentation (docs/, warnings are errors) into docs/_build/html
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test docs results bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[dev,miqp,parquet,docs,cluster,hardware]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/dma-opt demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q

docs: $(STAMP)
	$(BIN)/python -m sphinx -E -W --keep-going -q -b html docs docs/_build/html

results: $(STAMP)
	$(BIN)/python -m dma_opt.studies.make_results

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

lint: $(STAMP)
	$(BIN)/ruff check src tests

clean:
	rm -rf $(VENV) out docs/_build docs/api
