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
	@echo "piezod demo: the model, the simulated rig and the seed's two experiments, in lockstep."
	@echo "(The daemon, Zenoh and Rerun parts arrive with their issues; see README, Status.)"
	@echo
	$(BIN)/piezocal check profiles/lab-plate.yaml profiles/paper-example2.yaml
	@echo
	@echo "Seed Example 1 is not BIBO stable; piezocal check says why and exits 1:"
	-$(BIN)/piezocal check profiles/paper-example1.yaml
	@echo
	@mkdir -p demo
	$(BIN)/piezocal sweep --plot demo/sweep.png
	@for traj in square trapezoid; do for ctrl in fl pi open; do \
	  echo; $(BIN)/piezocal simulate --trajectory $$traj --controller $$ctrl --plot demo/$$traj-$$ctrl.png || exit 1; \
	done; done
	@echo
	@echo "Plots: demo/sweep.png and demo/<trajectory>-<controller>.png"

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python tools/bench/bench_model.py
	$(BIN)/python tools/bench/bench_sim.py
	$(BIN)/python tools/bench/bench_loop.py
	$(BIN)/python tools/bench/bench_rt.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
