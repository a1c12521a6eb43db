# syntax=docker/dockerfile:1
#
# VLDrive policy server, CPU image.
#
#   docker build -t vldrive:latest .
#   docker run --rm -p 8000:8000 -p 50051:50051 -e VLDRIVE_PRESET=vldrive-small vldrive:latest
#
# Two stages: `builder` installs torch (CPU wheel), generates the gRPC code and installs the
# project (non-editable) into /opt/venv; the runtime stage copies only that venv, no source
# tree and no build caches.

ARG PYTHON_IMAGE=python:3.11-slim

# ---------------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS builder

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# torch first, exactly 2.13.0, from the CPU index: the PyPI wheel of the same version is a
# CUDA build (several GB of libraries this image never uses). The project's own requirement
# (torch>=2.13,<2.14) is then already satisfied and pip leaves it alone.
RUN pip install --upgrade pip \
 && pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /src
COPY pyproject.toml README.md ./
COPY protos ./protos
COPY vldrive ./vldrive
COPY service ./service

# 1. The project's runtime dependencies as pyproject.toml declares them (no test extras).
RUN pip install .

# 2. Generate the gRPC code from the repository root: it writes vldrive/v1/policy_pb2.py and
#    policy_pb2_grpc.py. protoc comes from grpcio-tools, which pyproject.toml declares (so step 1
#    installed it, resolved together with grpcio and protobuf); should it ever be dropped from
#    the dependencies, the release matching the installed grpcio is installed here instead.
RUN if ! python -c "import grpc_tools" 2>/dev/null; then \
        pip install "grpcio-tools==$(python -c 'import grpc; print(grpc.__version__)')"; \
    fi \
 && python -m grpc_tools.protoc -I protos --python_out=. --grpc_python_out=. \
        protos/vldrive/v1/policy.proto \
 && test -f vldrive/v1/policy_pb2.py && test -f vldrive/v1/policy_pb2_grpc.py \
 && test -f vldrive/v1/__init__.py

# 3. Re-install the project itself (non-editable, now with the generated code), check that the
#    environment is consistent and that what the entry point needs imports from the installed
#    packages (from /, so the source tree in /src is not on sys.path).
RUN pip install --no-deps --force-reinstall . \
 && pip check \
 && cd / \
 && python -c "import apps.cli, wire.v1.policy_pb2, wire.v1.policy_pb2_grpc, service.server" \
 && find /opt/venv -name '__pycache__' -type d -prune -exec rm -rf {} +

# ---------------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime

LABEL org.opencontainers.image.title="vldrive" \
      org.opencontainers.image.description="VLDrive policy server (REST + gRPC), CPU build"

# Workers and threads are set on purpose, not left to the defaults. Inside a container
# os.cpu_count() reports the host's cores, not the container's CPU quota, so the server would
# start one engine worker per host core and oversubscribe the quota. Set VLDRIVE_WORKERS to
# the CPUs the container really gets; each worker runs torch on 1 thread (the model's ops are
# too small to split across cores: bench/results/capacity.md).
# OMP_WAIT_POLICY=PASSIVE: idle OpenMP workers sleep instead of spinning; measured here, a
# spinning 2-thread server next to one busy process went from ~50 ms to ~2.5 s per step.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_WAIT_POLICY=PASSIVE \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    VLDRIVE_WORKERS=2 \
    VLDRIVE_THREADS=1 \
    VLDRIVE_DEFAULT_CHECKPOINT=/opt/vldrive/checkpoints/vldrive-mini

COPY --from=builder /opt/venv /opt/venv
# the shipped default model (`make model` output, committed): what `vldrive serve` loads when
# no checkpoint is named
COPY checkpoints/vldrive-mini /opt/vldrive/checkpoints/vldrive-mini

# Unprivileged user with a fixed uid (10001) so volume permissions are predictable.
# /reports is where `vldrive-sim load --report /reports` writes; a fresh named volume mounted
# there inherits this ownership.
RUN groupadd --system --gid 10001 vldrive \
 && useradd --system --uid 10001 --gid 10001 --home-dir /home/vldrive --create-home \
        --shell /usr/sbin/nologin vldrive \
 && mkdir -p /reports /checkpoints \
 && chown 10001:10001 /reports /checkpoints

WORKDIR /home/vldrive
USER 10001:10001

# 8000: HTTP (REST, /livez, /readyz); 50051: gRPC
EXPOSE 8000 50051

# Ready = model loaded and the engine accepting work. slim images have no curl: use urllib.
# urlopen raises on any non-2xx answer or a refused connection, so the exit code is non-zero.
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]

# The server drains in-flight work on SIGTERM, then exits. Exec-form ENTRYPOINT so that
# `vldrive` itself receives the signal (no shell in between).
STOPSIGNAL SIGTERM

ENTRYPOINT ["vldrive"]
CMD ["serve", "--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
