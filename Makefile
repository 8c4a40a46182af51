# piezod: make demo | make test | make test-fast | make bench. Each target creates .venv on a fresh machine
# (only Python 3.11 and pip needed) and installs the project with its dev extra.

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast lint typecheck bench faults clean bluesky-demo

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	sh tools/install-chromium.sh
	touch $(STAMP)

demo: $(STAMP)
	@echo "piezod demo: the daemon on the simulated rig runs the seed's two experiments over Zenoh."
	@echo
	$(BIN)/python tools/demo.py
	@echo
	@echo "A stage: X and Y ticked in one loop (tools/config/sim-stage-xy.yaml), a raster and a Lissajous figure:"
	$(BIN)/python tools/demo_stage.py --out demo/stage-xy.png
	@echo
	@echo "The same trapezoid in lockstep simulation, FL against its baselines (plots in demo/):"
	@mkdir -p demo
	@for ctrl in fl pi open; do \
	  $(BIN)/piezocal simulate --trajectory trapezoid --controller $$ctrl --plot demo/trapezoid-$$ctrl.png | head -3 || exit 1; \
	done
	@echo
	@echo "The profiles: the default is class I; seed Example 1 is rejected (exit 1, reason given):"
	$(BIN)/piezocal check profiles/lab-plate.yaml | tail -4
	-$(BIN)/piezocal check profiles/paper-example1.yaml | tail -1
	@echo
	$(BIN)/piezocal sweep --plot demo/sweep.png | head -1
	@echo "Plots: demo/sweep.png, demo/trapezoid-{fl,pi,open}.png, demo/stage-xy.png"

# Bluesky: a RunEngine over piezod.bluesky's ophyd-async devices against the sim (docs/bluesky.md)
bluesky-demo: $(STAMP)
	$(BIN)/python tools/examples/bluesky_scan.py

lint: $(STAMP)
	$(BIN)/ruff check .

# mypy over piezod and the drivers, as [tool.mypy] in pyproject.toml says (docs/testing.md)
typecheck: $(STAMP)
	$(BIN)/mypy

# The suite (docs/testing.md): on every core at once (pytest-xdist), then the tests marked serial
# alone (they measure timing). PYTEST_WORKERS: how many at once (auto: one per core; 0: plain
# pytest, one process); PYTEST_ARGS: added to each pass (e.g. --durations=20). Exit status 5 of the
# serial pass is pytest's "no test selected" (PYTEST_ARGS named tests none of which is serial).
PYTEST_WORKERS ?= auto
PYTEST_ARGS    ?=
PYTEST_PAR      = $(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadgroup $(PYTEST_ARGS)

test: lint typecheck
	$(BIN)/lint-imports
	$(PYTEST_PAR) -m "not serial"
	$(BIN)/python -m pytest -m serial $(PYTEST_ARGS) || [ $$? -eq 5 ]

# the unit tests alone (tests/unit: no daemon, no network), in parallel: well under a minute
test-fast: $(STAMP)
	$(PYTEST_PAR) tests/unit

bench: $(STAMP)
	$(BIN)/python tools/bench/bench_model.py
	$(BIN)/python tools/bench/bench_sim.py
	$(BIN)/python tools/bench/bench_loop.py
	$(BIN)/python tools/bench/bench_scan.py
	$(BIN)/python tools/bench/bench_identify.py
	$(BIN)/python tools/bench/bench_identify_dynamic.py
	$(BIN)/python tools/bench/bench_identify_fl.py
	$(BIN)/python tools/bench/bench_bus.py
	$(BIN)/python tools/bench/bench_telemetry.py --live
	$(BIN)/python tools/bench/bench_runlog.py
	$(BIN)/python tools/bench/bench_export.py
	$(BIN)/python tools/bench/bench_repair.py
	$(BIN)/python tools/bench/bench_rt.py
	$(BIN)/python tools/bench/bench_servo.py
	$(BIN)/python tools/bench/bench_servo.py --rates 50000
	$(BIN)/python tools/bench/bench_servo.py --axes 3 --rates 20000
	$(BIN)/python tools/bench/bench_host.py
	$(BIN)/python tools/bench/bench_stage.py
	$(BIN)/python tools/bench/bench_multihost.py
	$(BIN)/python tools/bench/bench_faults.py
	$(BIN)/python tools/bench/bench_calibrate.py
	$(BIN)/python tools/bench/bench_panel.py
	$(BIN)/python tools/bench/bench_calibrate.py --realtime
	$(BIN)/python tools/benchmarks/bouc_wen.py

faults: $(STAMP)
	$(BIN)/python tools/bench/bench_faults.py $(FAULTS_ARGS)
	$(BIN)/python tools/bench/bench_hostile.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis .mypy_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
