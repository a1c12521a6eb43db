# The two commands of the README: `make serve` and `make test`. Each sets itself up.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed

.PHONY: setup serve test bench model eval clean

$(STAMP): pyproject.toml protos/vldrive/v1/policy.proto $(wildcard protos/alpasim_grpc/v0/*.proto)
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	# the CPU torch build lies on disk; any other spec would pull a multi-GB CUDA build
	$(VPY) -m pip install -q torch==2.13.0
	$(VPY) -m pip install -q -e '.[test]'
	# gRPC code generation: protos/vldrive/v1/policy.proto → wire/v1/policy_pb2*.py
	$(VPY) -c 'from wire.v1 import generate; generate()'
	# AlpaSim's egodriver contract: protos/alpasim_grpc/v0/*.proto → wire/egodriver/*_pb2*.py
	$(VPY) -c 'from wire.egodriver import generate; generate()'
	touch $(STAMP)

setup: $(STAMP)

HTTP_PORT ?= 8000
GRPC_PORT ?= 50051

# The policy server (REST on HTTP_PORT, gRPC on GRPC_PORT) on the default model.
serve: $(STAMP)
	$(VPY) -m apps.cli serve --http-port $(HTTP_PORT) --grpc-port $(GRPC_PORT)

test: $(STAMP)
	@scripts/ensure-test-tools.sh
	$(VPY) -m pytest

# The default model (checkpoints/vldrive-mini, committed): rebuilt by the project's own
# collect + train on the committed frozen encoder (scripts/make-model.sh, ~127 min on 2 cores)
# when missing.
MODEL := checkpoints/vldrive-mini/config.json
model: $(MODEL)
$(MODEL): | $(STAMP)
	scripts/make-model.sh

# Closed-loop evaluation of the default model on the tiny split (bench/results/closed_loop.md)
eval: $(STAMP)
	$(VPY) -m apps.cli eval --split tiny

bench: $(STAMP)
	$(VPY) bench/model_step.py

clean:
	rm -rf $(VENV) .pytest_cache
