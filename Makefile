# The README's two commands: `make demo` (the main job on the shipped defaults) and `make test`.
# Both bootstrap .venv/ once (re-used after) and install the package in editable mode.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.dbenet-installed

.PHONY: demo test bench system-deps clean-venv

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

system-deps:
	@bash scripts/ensure_system_deps.sh

demo: $(STAMP) system-deps
	$(PY) -m dbenet_ros.demo

test: $(STAMP) system-deps
	$(PY) -m pytest test -q -p no:cacheprovider

bench: $(STAMP) system-deps
	$(PY) -m pip install --quiet "kiss-icp>=1.3.0"
	$(PY) bench/compare.py

clean-venv:
	rm -rf $(VENV)
