# Two commands do all the set-up on a fresh machine:
#   make demo   set up, then run the main job
#   make test   set up, then run the tests (what CI runs)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.coophaul-installed
# what a truck gets: the runtime alone (packaging/onboard: onboard/ only, no torch), reinstalled when one of its files changes
ONBOARD_VENV ?= .venv-onboard
ONBOARD_STAMP := $(ONBOARD_VENV)/.coophaul-installed
ONBOARD_FILES := packaging/onboard/pyproject.toml $(shell find onboard -type f \( -name '*.py' -o -name '*.yaml' \
	-o -name '*.dbc' \))
OUT ?= out
# ROS 2 stays on 127.0.0.1: the CLI and the tests select tools/monitor/fastdds_loopback.xml (tools/monitor/ros_env.py)

.PHONY: demo test setup lint bench bench-onboard

$(STAMP): pyproject.toml tools/setup.sh
	bash tools/setup.sh $(VENV)
	touch $(STAMP)

$(ONBOARD_STAMP): $(ONBOARD_FILES) tools/setup.sh
	bash tools/setup.sh --onboard $(ONBOARD_VENV)
	touch $(ONBOARD_STAMP)

setup: $(STAMP)

# The main job: a quick swarm on the default site, trained, exported, scored (torch and ONNX), then run in the
# loop: simulated firmware + one onboard runtime process per truck over CAN.
demo: $(STAMP)
	@# the demo's own outputs from a previous run go first (train and export refuse to replace them); the keys stay
	rm -rf $(OUT)/demo-run $(OUT)/demo-bundle $(OUT)/fleet.mcap
	$(BIN)/coophaul site validate default
	$(BIN)/coophaul site show default --out $(OUT)/default-map.png
	$(BIN)/coophaul site baselines default
	$(BIN)/coophaul train --config maximum-fee0 --seeds 4 --out $(OUT)/demo-run
	$(BIN)/coophaul evaluate $(OUT)/demo-run
	test -f $(OUT)/keys/signing.key || $(BIN)/coophaul keys new --out $(OUT)/keys
	$(BIN)/coophaul export $(OUT)/demo-run --out $(OUT)/demo-bundle --key $(OUT)/keys/signing.key
	$(BIN)/coophaul evaluate $(OUT)/demo-run --backend onnx --bundle $(OUT)/demo-bundle
	@# the in-the-loop run ends with its own one-line verdict ("finished: 8/8 loads ..."); none of the quick swarms may
	@# learn the task (evaluate says so above), and then cannot finish in the loop either: that
	@# verdict ends the demo, not make
	@# the ROS 2 monitor watches it (one more node on the bus) and records it: open $(OUT)/fleet.mcap in Foxglove;
	@# where the set-up left ROS 2 out (a Python other than 3.11, tools/setup.sh says so) the run goes unwatched
	-$(BIN)/coophaul sim --bundle $(OUT)/demo-bundle --pub $(OUT)/keys/signing.pub --trucks 2 --link can \
		$$($(BIN)/python -c "import rclpy" 2>/dev/null && echo --ros --record $(OUT)/fleet.mcap)

lint: $(STAMP)
	$(BIN)/ruff check .

# the onboard-only install runs the runtime too (tests/runtime/test_isolation.py)
# the suite in PYTEST_WORKERS processes (pytest-xdist), a test file to each in turn: the files that start the fleet
# (hubs, worlds, runtimes) keep their module fixtures and ports to themselves
PYTEST_WORKERS ?= 2
test: $(STAMP) $(ONBOARD_STAMP) lint
	COOPHAUL_ONBOARD_PYTHON=$(abspath $(ONBOARD_VENV))/bin/python $(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) \
		--dist loadfile

bench: $(STAMP)
	$(BIN)/coophaul bench env

# the truck runtime's budgets, measured in a truck's install
bench-onboard: $(STAMP) $(ONBOARD_STAMP)
	$(BIN)/coophaul bench onboard --json --onboard-python $(abspath $(ONBOARD_VENV))/bin/python
