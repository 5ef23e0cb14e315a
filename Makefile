# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench fuzz clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/cabbie demo --out runs/demo

test: $(STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/mypy
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/ruff format --check src tests bench
	$(BIN)/mypy

# tests/fuzz with 10x the examples `make test` runs (new draws each run), and the SIGKILL tests
# of ingest, forecast and train at 3 seeded points each (minutes).
fuzz: $(STAMP)
	CABBIE_FUZZ=long CABBIE_CRASH_KILLS=3 $(BIN)/pytest -q tests/fuzz tests/test_crash_safety.py

bench: $(STAMP)
	$(BIN)/python bench/ingest.py
	$(BIN)/python bench/forecast.py
	$(BIN)/python bench/vin.py
	$(BIN)/python bench/serve.py

clean:
	rm -rf $(VENV) runs
