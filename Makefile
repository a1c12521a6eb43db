# The two commands of the README: `make serve` and `make test`. Each sets itself up.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed

.PHONY: setup serve test bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	# the CPU torch build lies on disk; any other spec would pull a multi-GB CUDA build
	$(VPY) -m pip install -q torch==2.13.0
	$(VPY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# Until the server exists: a smoke run of the default model (a few real steps, timed).
serve: $(STAMP)
	$(VPY) -m vldrive.cli smoke --preset vldrive-small

test: $(STAMP)
	$(VPY) -m pytest

bench: $(STAMP)
	$(VPY) bench/model_step.py

clean:
	rm -rf $(VENV) .pytest_cache
