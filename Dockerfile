# syntax=docker/dockerfile:1
#
# VLDrive, CPU images: two targets, each holding exactly what it runs.
#
#   docker build -t vldrive:latest .                            # the policy server (the default)
#   docker build --target client -t vldrive-sim:latest .        # the client: vldrive-sim, no torch
#   docker run --rm -p 8000:8000 -p 50051:50051 -e VLDRIVE_PRESET=vldrive-small vldrive:latest
#   docker run --rm vldrive-sim:latest load --url http://HOST:8000 --vehicles 8 --rate 10 --duration 60
#
# Each target has a build stage that copies only its own packages and runs
# scripts/image-install.sh (torch 2.13.0 CPU + '.[server]', or '.[sim]'; gRPC code generation;
# non-editable install; pip check; import check) into /opt/venv, and a runtime stage that copies
# only that venv, no source tree and no build caches. Build stages run that script and nothing
# else: tests/test_image_sets.py repeats each build stage's COPYs and its script into a fresh
# virtual environment and runs the entry point, so anything a build needs goes in the script.

ARG PYTHON_IMAGE=python:3.11-slim

# ---------------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS server-build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

# torch 2.13.0 comes from the CPU index: the PyPI wheel of that version is a CUDA build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
COPY pyproject.toml README.md ./
COPY scripts/image-install.sh ./scripts/
COPY protos ./protos
COPY wire ./wire
COPY vldrive ./vldrive
COPY service ./service
COPY apps ./apps

RUN scripts/image-install.sh server

# ---------------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS client-build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
COPY pyproject.toml README.md ./
COPY scripts/image-install.sh ./scripts/
COPY protos ./protos
COPY wire ./wire
COPY sim ./sim

RUN scripts/image-install.sh client

# ---------------------------------------------------------------------------------------------
# The client: `vldrive-sim` (load generator, closed-loop driver), what the compose file's
# `loadtest` profile runs against the server.
FROM ${PYTHON_IMAGE} AS client

LABEL org.opencontainers.image.title="vldrive-sim" \
      org.opencontainers.image.description="VLDrive client side: load generator and closed-loop simulator (no torch)"

# One thread for numpy's BLAS: the client shares the host with the server it loads.
# MPLCONFIGDIR: matplotlib's cache dir (the report's plots), writable by the non-root user.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MPLCONFIGDIR=/tmp

COPY --from=client-build /opt/venv /opt/venv

# Unprivileged user with a fixed uid (10001) so volume permissions are predictable.
# /reports is where `vldrive-sim load --report /reports` writes; a fresh named volume mounted
# there inherits this ownership.
RUN groupadd --system --gid 10001 vldrive \
 && useradd --system --uid 10001 --gid 10001 --home-dir /home/vldrive --create-home \
        --shell /usr/sbin/nologin vldrive \
 && mkdir -p /reports \
 && chown 10001:10001 /reports

WORKDIR /home/vldrive
USER 10001:10001

ENTRYPOINT ["vldrive-sim"]
CMD ["--help"]

# ---------------------------------------------------------------------------------------------
# The policy server. Last, so that a plain `docker build .` builds it.
FROM ${PYTHON_IMAGE} AS server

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

COPY --from=server-build /opt/venv /opt/venv
# the shipped default model (`make model` output, committed): what `vldrive serve` loads when
# no checkpoint is named
COPY checkpoints/vldrive-mini /opt/vldrive/checkpoints/vldrive-mini

# Unprivileged user with a fixed uid (10001) so volume permissions are predictable;
# /checkpoints is where a mounted volume of further checkpoints goes (docker-compose.yml).
RUN groupadd --system --gid 10001 vldrive \
 && useradd --system --uid 10001 --gid 10001 --home-dir /home/vldrive --create-home \
        --shell /usr/sbin/nologin vldrive \
 && mkdir -p /checkpoints \
 && chown 10001:10001 /checkpoints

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

# On 0.0.0.0 the server refuses to start without VLDRIVE_API_KEY (comma-separated, one key
# per client) unless VLDRIVE_ALLOW_UNAUTHENTICATED=1 says anyone who reaches the port may drive.
ENTRYPOINT ["vldrive"]
CMD ["serve", "--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
