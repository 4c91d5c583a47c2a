# needle_steering: `make demo` and `make test` work on a fresh clone (they make .venv first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
NS := $(VENV)/bin/needle-steering
STAMP := $(VENV)/.installed
OUT := out

.PHONY: all venv demo bags colcon-check test test-core bench clean

all: test

$(STAMP): setup.py setup.cfg constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade 'pip>=23' 'setuptools<80' wheel
	$(PY) -m pip install -q -c constraints.txt -e '.[ros,study,test,live]'
	touch $(STAMP)

venv: $(STAMP)

# The closed loop as ROS 2 node processes, recorded, then the report and figure of the bag.
demo: $(STAMP)
	mkdir -p $(OUT)
	$(NS) plan config/scenes/prostate-10.yaml --seed 1 -o $(OUT)/prostate-10.plan.json \
		--plot $(OUT)/prostate-10.png
	rm -rf $(OUT)/demo-bag
	$(NS) run config/scenes/biopsy-3d-7-moving.yaml --seed 1 --record $(OUT)/demo-bag
	$(NS) report $(OUT)/demo-bag --json $(OUT)/demo-report.json --plot $(OUT)/demo.png

# The committed sample bag (bags/README.md); node logs are left out (machine-specific).
bags: $(STAMP)
	rm -rf bags/short-3d-2
	$(NS) run config/scenes/short-3d-2.yaml --seed 1 --record bags/short-3d-2
	rm -rf bags/short-3d-2/logs

# colcon build + colcon test of the package in a temporary workspace (also part of make test).
colcon-check: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider test/test_colcon.py

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider

test-core: $(STAMP)
	NEEDLE_STEERING_CORE_ONLY=1 $(PY) -m pytest -q -p no:cacheprovider -m 'not ros'

bench: $(STAMP)
	$(NS) bench --out $(OUT)/bench

clean:
	rm -rf $(VENV) $(OUT) build install log *.egg-info
