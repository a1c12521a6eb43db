# VLDrive policy server.
#
#   docker compose up                         # the server only (REST :8000, gRPC :50051)
#   docker compose --profile loadtest up      # server + a load-test run against it
#   docker compose --profile loadtest build   # both images (Dockerfile targets server, client)
#   docker compose --profile loadtest up --abort-on-container-exit --exit-code-from loadtest
#                                             # the same, stopping when the load test ends
#   docker-compose ... (v1.28+) works the same
#
# The fleet (README "Fleet"): HAProxy in front of three replicas sharing a Redis session journal,
# so a session survives the replica it lives on. Name the services (naming one also starts what
# it depends on) so that the single `server` above is not started beside them:
#   docker compose --profile fleet up proxy   # proxy (REST :8080, gRPC :50052) + 3 replicas + redis
#   docker compose --profile fleet-loadtest up --abort-on-container-exit \
#       --exit-code-from fleet-loadtest fleet-loadtest   # the same + a load test through the proxy
# The proxy's configuration is deploy/haproxy.cfg, rendered from deploy/haproxy.cfg.template by
# `python -m deploy.fleet haproxy-config -o deploy/haproxy.cfg` (the template the on-host fleet,
# deploy/fleet.py, uses too; tests/test_fleet.py checks the two agree).
#
# No top-level `version:` key: Compose v2 treats it as obsolete (and warns), and docker-compose
# v1 >= 1.27 reads a file without it as the Compose Specification, the same schema it uses for
# any "2.x"/"3.x" string. Profiles need v1.28+ anyway, so every client that can run this file
# accepts it. Everything below (healthcheck start_period, depends_on conditions, profiles,
# init, cpus) is part of that specification.
#
# Settings come from VLDRIVE_* variables: export them or put them in a `.env` file next to
# this one; the defaults below apply otherwise.

# One replica of the fleet (the server image, its own command; the journal by environment).
x-replica: &replica
  build:
    context: .
    target: server
  image: ${VLDRIVE_IMAGE:-vldrive:latest}
  profiles: ["fleet", "fleet-loadtest"]
  init: true
  expose: ["8000", "50051"]         # reached through the proxy only
  environment:
    VLDRIVE_PRESET: ${VLDRIVE_PRESET:-vldrive-mini}
    VLDRIVE_DTYPE: ${VLDRIVE_DTYPE:-fp32}
    VLDRIVE_STATE_STORE: redis://redis:6379/0
    # three replicas share the host: one worker, one thread each unless told otherwise
    VLDRIVE_WORKERS: ${VLDRIVE_REPLICA_WORKERS:-1}
    VLDRIVE_THREADS: ${VLDRIVE_THREADS:-1}
    OMP_NUM_THREADS: ${VLDRIVE_THREADS:-1}
    MKL_NUM_THREADS: ${VLDRIVE_THREADS:-1}
    VLDRIVE_CHECKPOINT:
    VLDRIVE_API_KEY:
  healthcheck:
    test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 60s
  depends_on:
    redis:
      condition: service_healthy
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped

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

  # ---- the fleet (profiles fleet, fleet-loadtest) ----------------------------------------
  redis:
    profiles: ["fleet", "fleet-loadtest"]
    image: ${VLDRIVE_REDIS_IMAGE:-redis:7.0}
    # the journal only needs to outlive a replica, not Redis itself: no snapshots, no AOF
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    expose: ["6379"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  replica-0: *replica
  replica-1: *replica
  replica-2: *replica

  proxy:
    profiles: ["fleet", "fleet-loadtest"]
    image: ${VLDRIVE_HAPROXY_IMAGE:-haproxy:2.6}
    volumes:
      - ./deploy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "${VLDRIVE_PROXY_HTTP_PORT:-8080}:8000"     # REST (HTTP/1.1), hashed on /v1/sessions/{id}
      - "${VLDRIVE_PROXY_GRPC_PORT:-50052}:50051"   # gRPC (h2c), hashed on x-session-id
    depends_on:
      replica-0:
        condition: service_healthy
      replica-1:
        condition: service_healthy
      replica-2:
        condition: service_healthy
    stop_signal: SIGUSR1            # HAProxy's soft stop: finish the requests in flight
    restart: unless-stopped

  fleet-loadtest:
    profiles: ["fleet-loadtest"]
    build:
      context: .
      target: client
    image: ${VLDRIVE_SIM_IMAGE:-vldrive-sim:latest}
    init: true
    command:
      - load
      # through the proxy; gRPC: VLDRIVE_FLEET_URL=proxy:50051 VLDRIVE_SIM_TRANSPORT=grpc
      - --url
      - ${VLDRIVE_FLEET_URL:-http://proxy:8000}
      - --transport
      - ${VLDRIVE_SIM_TRANSPORT:-rest}
      - --vehicles
      - "${VLDRIVE_SIM_VEHICLES:-12}"
      - --rate
      - "${VLDRIVE_SIM_RATE:-10}"
      - --duration
      - "${VLDRIVE_SIM_DURATION:-60}"
      - --report
      - /reports
    environment:
      VLDRIVE_API_KEY:
      VLDRIVE_THREADS: 1
      MPLCONFIGDIR: /tmp
      OMP_NUM_THREADS: 1
    depends_on:
      proxy:
        condition: service_started
    volumes:
      - reports:/reports
    restart: "no"

volumes:
  reports:
