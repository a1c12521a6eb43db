# VLDrive policy server.
#
#   docker compose up                         # the server only (REST :8000, gRPC :50051)
#   docker compose --profile loadtest up      # server + a load-test run against it
#   docker compose --profile loadtest build   # both images (Dockerfile targets server, client)
#   docker compose --profile loadtest up --abort-on-container-exit --exit-code-from loadtest
#                                             # the same, stopping when the load test ends
#   docker-compose ... (v1.28+) works the same
#
# No top-level `version:` key: Compose v2 treats it as obsolete (and warns), and docker-compose
# v1 >= 1.27 reads a file without it as the Compose Specification, the same schema it uses for
# any "2.x"/"3.x" string. Profiles need v1.28+ anyway, so every client that can run this file
# accepts it. Everything below (healthcheck start_period, depends_on conditions, profiles,
# init, cpus) is part of that specification.
#
# Settings come from VLDRIVE_* variables: export them or put them in a `.env` file next to
# this one; the defaults below apply otherwise.

services:
  server:
    build:
      context: .
      target: server                # torch (CPU) + model core + service: the `vldrive` command
    image: ${VLDRIVE_IMAGE:-vldrive:latest}
    init: true                      # tiny init as PID 1: forwards SIGTERM, reaps children
    ports:
      - "8000:8000"                 # HTTP: REST, /livez, /readyz
      - "50051:50051"               # gRPC
    environment:
      VLDRIVE_PRESET: ${VLDRIVE_PRESET:-vldrive-mini}
      VLDRIVE_DTYPE: ${VLDRIVE_DTYPE:-fp32}
      # workers = the CPUs this container really gets (os.cpu_count() in a container is the
      # host's count), one torch thread each: the model's ops are too small to split across
      # cores (bench/results/capacity.md); co-located processes (loadtest below) 1 thread.
      VLDRIVE_WORKERS: ${VLDRIVE_WORKERS:-2}
      VLDRIVE_THREADS: ${VLDRIVE_THREADS:-1}
      OMP_NUM_THREADS: ${VLDRIVE_THREADS:-1}
      MKL_NUM_THREADS: ${VLDRIVE_THREADS:-1}
      # No default: passed through only when set on the host (or in .env), otherwise unset
      # in the container. A checkpoint path is a path inside the container, e.g.
      # /checkpoints/vldrive-small with the volume below uncommented.
      VLDRIVE_CHECKPOINT:
      # The server listens on 0.0.0.0 here and refuses to start without a key, unless
      # VLDRIVE_ALLOW_UNAUTHENTICATED=1 says anyone who reaches the port may drive:
      #   VLDRIVE_API_KEY=key-a,key-b docker compose up      (one key per client)
      VLDRIVE_API_KEY:
      VLDRIVE_ALLOW_UNAUTHENTICATED:
    # volumes:
    #   - ./checkpoints:/checkpoints:ro
    #
    # CPU limits: set them together with the thread count above (same number), e.g.
    #   cpus: 2
    # Left unset here because a limit above the host's core count is an error at `up`.
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s
    stop_signal: SIGTERM
    stop_grace_period: 30s          # the server drains in-flight steps on SIGTERM
    restart: unless-stopped

  loadtest:
    profiles: ["loadtest"]
    build:
      context: .
      target: client                # sim + wire, no torch; its entry point is `vldrive-sim`
    image: ${VLDRIVE_SIM_IMAGE:-vldrive-sim:latest}
    init: true
    command:
      - load
      # REST: http://server:8000; gRPC: VLDRIVE_SIM_URL=server:50051 VLDRIVE_SIM_TRANSPORT=grpc
      - --url
      - ${VLDRIVE_SIM_URL:-http://server:8000}
      - --transport
      - ${VLDRIVE_SIM_TRANSPORT:-rest}
      - --vehicles
      - "${VLDRIVE_SIM_VEHICLES:-8}"
      - --rate
      - "${VLDRIVE_SIM_RATE:-10}"
      - --duration
      - "${VLDRIVE_SIM_DURATION:-60}"
      - --report
      - /reports
    environment:
      VLDRIVE_API_KEY:
      VLDRIVE_THREADS: 1            # shares the cores with the server: one thread
      MPLCONFIGDIR: /tmp            # matplotlib's cache dir, writable by the non-root user
      OMP_NUM_THREADS: 1
    depends_on:
      server:
        condition: service_healthy
    # A named volume inherits the image's /reports ownership (uid 10001), so the non-root user
    # can write to it. Copy the report out with e.g.
    #   docker compose --profile loadtest cp loadtest:/reports ./reports
    volumes:
      - reports:/reports
    restart: "no"

volumes:
  reports:
