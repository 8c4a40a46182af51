# piezod: make demo | make test | make bench. Each target creates .venv on a fresh machine
# (only Python 3.11 and pip needed) and installs the project with its dev extra.

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	@echo "piezod demo (this release: the model core). The full demo - daemon, simulated rig,"
	@echo "trajectories over Zenoh, a Rerun recording - arrives with the daemon; see README, Status."
	@echo
	$(BIN)/piezocal check profiles/lab-plate.yaml profiles/paper-example2.yaml
	@echo
	@echo "Seed Example 1 is not BIBO stable; piezocal check says why and exits 1:"
	-$(BIN)/piezocal check profiles/paper-example1.yaml

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python tools/bench/bench_model.py
	$(BIN)/python tools/bench/bench_sim.py
	$(BIN)/python tools/bench/bench_loop.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
