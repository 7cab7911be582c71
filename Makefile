# hil-tuner — set-up, demo, tests and benchmarks. Everything a fresh machine needs is installed here.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
PIP     := $(BIN)/pip install -c constraints.txt
STAMP   := $(VENV)/.installed

.PHONY: setup demo test test-host test-vcan vcan-deps bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(PIP) -q torch==2.13.0
	$(PIP) -q -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(BIN)/hil-tune demo --out demo-out
	@echo
	@echo "Open the operator console on the demo session:"
	@echo "  $(BIN)/hil-tune console --session demo-out/session.db"

test: test-host test-vcan

test-host: setup
	$(BIN)/python -m pytest -q

# SocketCAN tests: qemu + Debian's kernel (ships vcan.ko) + virtme-ng + can-utils, installed once
vcan-deps: setup
	bash tests/vcan/install_deps.sh

test-vcan: setup vcan-deps
	bash tests/vcan/run_vm.sh

bench: setup
	$(BIN)/hil-tune bench sim-speed --json --out bench/results/sim_speed.json

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .vcan-out *.egg-info
