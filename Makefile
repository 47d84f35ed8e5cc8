# `make demo` and `make test` bootstrap .venv on first use (Python >= 3.11 needed).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo demo-offline test lint bench bench-fleet results clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "pfleet needs Python >= 3.11, found " + sys.version.split()[0])'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pfleet loopback --mission 1

demo-offline: $(STAMP)
	$(BIN)/python -m sim.demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/pfleet bench

# the fleet's scale curve K = 2..16 (about 6 min; run it on an otherwise idle machine)
bench-fleet: $(STAMP)
	$(BIN)/pfleet bench fleet --figure docs/figures/fleet_scale.png

results: $(STAMP)
	$(BIN)/python -m sim.report_results --work runs/results --out docs/results.md --readme README.md

clean:
	rm -rf $(VENV) build *.egg-info
