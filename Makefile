# `make demo` and `make test` bootstrap .venv on first use (Python >= 3.11 needed).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo demo-offline test lint bench bench-fleet results clean lab-deps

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

test: $(STAMP) lab-deps
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

# What some tests need beyond pip, installed where we can (root with apt-get): nftables
# for the netns outage tests, Debian's chromium for the web view's browser test, strace
# and systemd-analyze for the units' sandbox tests. Without them those tests skip and
# say why.
lab-deps:
	@for need in nft:nftables chromium:chromium strace:strace systemd-analyze:systemd; do \
	  cmd=$${need%%:*}; pkg=$${need##*:}; \
	  if [ "$$(id -u)" = 0 ] && ! command -v $$cmd >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then \
	    echo "lab-deps: installing $$pkg (apt-get)"; \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$pkg >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$pkg >/dev/null 2>&1; } || \
	    echo "lab-deps: could not install $$pkg; the tests that need it will skip"; \
	  fi; \
	done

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
