# needle_steering: `make demo` and `make test` work on a fresh clone (they make .venv first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
NS := $(VENV)/bin/needle-steering
STAMP := $(VENV)/.installed
OUT := out

.PHONY: all venv demo test test-core bench clean

all: test

$(STAMP): setup.py setup.cfg constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade 'pip>=23' 'setuptools<80' wheel
	$(PY) -m pip install -q -c constraints.txt -e '.[ros,test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	mkdir -p $(OUT)
	$(NS) plan config/scenes/prostate-10.yaml --seed 1 -o $(OUT)/prostate-10.plan.json \
		--plot $(OUT)/prostate-10.png

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider

test-core: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -m 'not ros'

bench: $(STAMP)
	$(NS) bench --out $(OUT)/bench

clean:
	rm -rf $(VENV) $(OUT) build install log *.egg-info
