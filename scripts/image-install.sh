#!/bin/sh
# One image's package set, installed into the Python environment whose `python` is first on
# PATH (the image's /opt/venv), from the current directory: the source files the Dockerfile
# copied for that image.
#
#   scripts/image-install.sh server    torch 2.13.0 (CPU build) + '.[server]': vldrive/, service/,
#                                      apps/, wire/ and the `vldrive` command
#   scripts/image-install.sh client    '.[sim]': sim/, wire/ and the `vldrive-sim` command; no torch
#
# The Dockerfile's build stages run this and nothing else, and tests/test_image_sets.py runs it
# into fresh virtual environments from a copy of what those stages copy, so what the tests
# check is what the images hold. TORCH_INDEX_URL: where torch comes from (the Dockerfile sets
# the CPU index; empty = pip's configured index, e.g. a local mirror holding the CPU wheel).
set -eu

role="${1:-}"
case "$role" in
  server)
    extras=server
    # what `vldrive serve` needs at run time, imported from the installed packages
    modules="apps.cli service.server service.rest service.grpc_server service.egodriver vldrive.model wire.errors wire.v1.policy_pb2 wire.v1.policy_pb2_grpc wire.egodriver.egodriver_pb2_grpc"
    ;;
  client)
    extras=sim
    modules="sim.cli sim.load sim.report sim.client sim.drive sim.scenarios wire.errors wire.v1.policy_pb2 wire.v1.policy_pb2_grpc"
    ;;
  *)
    echo "usage: $0 server|client (got '${role}')" >&2
    exit 2
    ;;
esac

python -m pip install --upgrade pip

if [ "$role" = server ]; then
  # torch first, exactly 2.13.0: the PyPI wheel of that version is a CUDA build (several GB of
  # libraries the image never uses); from the CPU index it is not. The extra's own requirement
  # (torch>=2.13,<2.14) is then already satisfied and pip leaves it alone.
  python -m pip install torch==2.13.0 ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
fi

# 1. The dependencies as pyproject.toml declares them for this image (base + one extra).
python -m pip install ".[$extras]"

# 2. The gRPC code, protos/vldrive/v1/policy.proto -> wire/v1/policy_pb2*.py (protoc from
#    grpcio-tools, a base dependency, so step 1 installed it together with a matching protobuf).
python -c 'from wire.v1 import generate; generate()'
test -f wire/v1/policy_pb2.py
test -f wire/v1/policy_pb2_grpc.py
#    and AlpaSim's egodriver contract, protos/alpasim_grpc/v0/*.proto -> wire/egodriver/*_pb2*.py
python -c 'from wire.egodriver import generate; generate()'
test -f wire/egodriver/egodriver_pb2.py
test -f wire/egodriver/egodriver_pb2_grpc.py

# 3. The project again, non-editable, now with the generated code; the environment must be
#    consistent, and what the entry point needs must import from the installed packages (from
#    /, so that the source directory is not on sys.path).
python -m pip install --no-deps --force-reinstall .
python -m pip check
cd /
python -c 'import importlib, sys
for m in sys.argv[1:]:
    importlib.import_module(m)' $modules
if [ "$role" = server ]; then
  python -c 'import torch, sys; sys.exit(0 if torch.version.cuda is None else "torch is a CUDA build: " + torch.__version__)'
else
  python -c 'import importlib.util, sys; sys.exit("torch is installed in the client set" if importlib.util.find_spec("torch") else 0)'
fi

# 4. No bytecode caches in the image (pip compiles them at install; they are rebuilt in memory).
find "$(python -c 'import sys; print(sys.prefix)')" -name __pycache__ -type d -prune -exec rm -rf {} +
