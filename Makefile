# flatmpc: `make help` lists the targets.
PYTHON_BOOT ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.install.stamp
DESIGN ?= codegen/build/design.json
BUILD  := codegen/build

.DEFAULT_GOAL := help
.PHONY: help install test lint codegen embedded bench instructions sim fly figures notebooks montecarlo mutation clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	@command -v gcc >/dev/null || { echo "gcc is missing: apt-get install -y gcc (or run .ci/run)"; exit 1; }
	$(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

install: $(STAMP) ## create .venv and install flatmpc with its dev tools

codegen: $(STAMP) ## generate and compile our C solver (codegen/build/) and CasADi's (codegen/build-casadi/)
	$(PY) -m flatmpc codegen --out $(BUILD)
	$(PY) -m flatmpc codegen --solver casadi --out $(BUILD)-casadi

embedded: $(STAMP) ## float solver + step cross-built for the STM32F405, run in QEMU: codegen/build/cortex-m4/report.json
	$(PY) -m flatmpc.embedded --out $(BUILD)/cortex-m4

test: $(STAMP) codegen ## run the whole test suite (what CI runs): computing tests in parallel (idle workers steal queued ones), then the real-time flights
	$(PY) -m pytest -n 2 --dist worksteal -q -m 'not hardware and not realtime'
	$(PY) -m pytest -q -m 'realtime and not hardware'

lint: $(STAMP) ## ruff and mypy
	$(VENV)/bin/ruff check flatmpc firmware_bridge tests notebooks codegen/tests
	$(VENV)/bin/ruff format --check flatmpc firmware_bridge tests notebooks codegen/tests
	$(VENV)/bin/mypy

bench: $(STAMP) codegen ## benchmarks side by side: solvers (ratios), synthesis, one episode, the bridge
	$(PY) -m flatmpc bench --bridge

sim: $(STAMP) codegen ## the main job: a simulated flight of Ref. 2 through the real bridge on the mock radio
	$(PY) -m flatmpc fly --ref circle

fly: $(STAMP) codegen ## fly a real Crazyflie: make fly URI=radio://... QTM=host BODY=name [ARM=--arm]
	$(PY) -m flatmpc fly --uri $(URI) --qtm $(QTM) --body $(BODY) $(ARM)

figures: $(STAMP) codegen ## Figs. 2, 3, 5-8 of both references (simulation) into figures/
	$(PY) -m flatmpc sim --ref waypoints --plot figures
	$(PY) -m flatmpc sim --ref circle --plot figures

MISMATCH := --plant-drag 0.4,0.4,0.5 --inner-loop 0.1
CALIBRATED := build/calibrated.toml
montecarlo: $(STAMP) codegen ## 4 x 1000 episodes on the paper's plant, then on the mismatched plant with a calibrated W
	$(PY) -m flatmpc sim --ref waypoints --disturbance uniform --runs 1000 --json
	$(PY) -m flatmpc sim --ref waypoints --disturbance vertex --runs 1000 --json
	$(PY) -m flatmpc sim --ref circle --disturbance uniform --runs 1000 --json
	$(PY) -m flatmpc sim --ref circle --disturbance vertex --runs 1000 --json
	@# W from data: traces of the mismatched plant with w at the vertices of the 0.01 box (seeds
	@# apart from the Monte Carlo's 0..999); the uncalibrated design may see violations (exit 1)
	mkdir -p build/calibration && cp configs/crazyflie-montecarlo.toml $(CALIBRATED)
	for r in waypoints circle; do for s in 5000 5001 5002 5003 5004; do \
	  $(PY) -m flatmpc sim --config configs/crazyflie-montecarlo.toml --ref $$r $(MISMATCH) --disturbance vertex \
	    --w-inject 0.01 --seed $$s --trace build/calibration/$$r-$$s.csv --json > /dev/null; test $$? -le 1 || exit 1; \
	done; done
	$(PY) -m flatmpc calibrate build/calibration/*.csv --config configs/crazyflie-montecarlo.toml --margin 1.2 --out $(CALIBRATED)
	$(PY) -m flatmpc sim --config $(CALIBRATED) --ref waypoints $(MISMATCH) --disturbance uniform --w-inject 0.01 --runs 1000 --json
	$(PY) -m flatmpc sim --config $(CALIBRATED) --ref waypoints $(MISMATCH) --disturbance vertex --w-inject 0.01 --runs 1000 --json
	$(PY) -m flatmpc sim --config $(CALIBRATED) --ref circle $(MISMATCH) --disturbance uniform --w-inject 0.01 --runs 1000 --json
	$(PY) -m flatmpc sim --config $(CALIBRATED) --ref circle $(MISMATCH) --disturbance vertex --w-inject 0.01 --runs 1000 --json

notebooks: $(STAMP) codegen ## execute the notebooks into build/notebooks
	$(PY) -m flatmpc.notebooks

instructions: $(STAMP) ## instructions per solve of our C solver on the bench's states (callgrind; independent of the machine's speed)
	$(PY) codegen/tests/instructions.py

mutation: $(STAMP) ## mutation testing of the safety, control and simulation paths into build/mutation.json (not in CI)
	$(PY) -m flatmpc codegen --out $(BUILD)
	$(PY) tests/mutation/run.py

clean: ## remove build outputs (not the venv)
	rm -rf $(BUILD) $(BUILD)-casadi build figures flight_logs .pytest_cache .mypy_cache .ruff_cache
