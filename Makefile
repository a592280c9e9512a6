# Two commands do all the set-up on a fresh machine:
#   make demo   set up, then run the main job
#   make test   set up, then run the tests (what CI runs)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.coophaul-installed
OUT ?= out
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: demo test setup lint bench

$(STAMP): pyproject.toml tools/setup.sh
	bash tools/setup.sh $(VENV)
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/coophaul site validate default
	$(BIN)/coophaul site show default --out $(OUT)/default-map.png
	$(BIN)/coophaul site baselines default

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/coophaul bench env
