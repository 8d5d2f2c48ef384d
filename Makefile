# Two entry points for a fresh machine; each creates its own virtual environment.
#   make demo  -- set up and run the main job (writes results under out/demo)
#   make test  -- set up and run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test results bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[dev,miqp,parquet]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/dma-opt demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q

results: $(STAMP)
	$(BIN)/python -m dma_opt.studies.make_results

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

lint: $(STAMP)
	$(BIN)/ruff check src tests

clean:
	rm -rf $(VENV) out
