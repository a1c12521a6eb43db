"""Container deployment files: Dockerfile, .dockerignore, docker-compose.yml.

No Docker engine is needed. The files are parsed and checked for what the deployment relies on
(CPU torch pin, non-root user, health check on /readyz, the server command, ports, the
load-test profile); `docker-compose config` validates the compose file where that binary is
installed; and the image's entry command is started from this checkout's environment to show
that it really serves, becomes ready, and exits 0 on SIGTERM. tests/test_image_sets.py installs
each image's package set the way the Dockerfile does and runs the entry points from there.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import yaml

from container_helpers import (
    DOCKERFILE, DOCKERIGNORE, INSTALL_SCRIPT, REPO, copy_args, exec_form, free_port,
    ignored, dockerignore_patterns, image_command, image_env, instructions, last,
    serve_then_sigterm, stage_args, stage_name, stage_named, stages, two_ports,
)

COMPOSE = REPO / "docker-compose.yml"

SERVE_CMD = ["vldrive", "serve", "--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
# the Dockerfile's stages: a build stage per image, then the runtime stages; the server last,
# so that a plain `docker build .` builds it
BUILD_STAGES = {"server": "server-build", "client": "client-build"}
# environment variables a container may set that are not the server's own settings
THREAD_VARS = {"OMP_NUM_THREADS", "MKL_NUM_THREADS"}
OTHER_ALLOWED_ENV = {"MPLCONFIGDIR"}   # matplotlib cache dir for the non-root user
# the fleet topology (profiles fleet / fleet-loadtest): proxy + redis + three replicas
REPLICAS = ["replica-0", "replica-1", "replica-2"]
FLEET = {"redis", "proxy", *REPLICAS}
SERVICES = {"server", "loadtest", "fleet-loadtest", *FLEET}
THIRD_PARTY = {"redis", "proxy"}       # upstream images, configured by command / file, no env


@pytest.fixture(scope="module")
def dockerfile() -> str:
    assert DOCKERFILE.is_file(), "Dockerfile missing at the repository root"
    return DOCKERFILE.read_text()


@pytest.fixture(scope="module")
def final_stage(dockerfile) -> list[tuple[str, str]]:
    return stages(dockerfile)[-1]


@pytest.fixture(scope="module")
def client_stage(dockerfile) -> list[tuple[str, str]]:
    return stage_named(dockerfile, "client")


@pytest.fixture(scope="module")
def install_script() -> str:
    path = REPO / INSTALL_SCRIPT
    assert path.is_file(), f"{INSTALL_SCRIPT} missing"
    return path.read_text()


def _script_commands(script: str) -> list[str]:
    """The script's commands, one per logical line, comments dropped."""
    out, buf = [], ""
    for raw in script.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        out.append(buf + line)
        buf = ""
    return out


def _healthcheck_cmd(final_stage) -> list[str]:
    hc = last(final_stage, "HEALTHCHECK")
    assert hc is not None, "final stage has no HEALTHCHECK"
    m = re.search(r"\bCMD\s+(\[.*\])\s*$", hc)
    assert m, f"HEALTHCHECK should use the exec form CMD [...]: {hc!r}"
    return exec_form(m.group(1))


def _user_is_root(user: str) -> bool:
    name = user.split(":", 1)[0].strip()
    return name in ("", "root", "0")


# --- Dockerfile checks ------------------------------------------------------------------------

def test_dockerfile_base_image_is_python_311_slim(dockerfile):
    args = {}
    for w, a in instructions(dockerfile):
        if w == "ARG" and "=" in a:
            k, v = a.split("=", 1)
            args[k.strip()] = v.strip().strip('"')
    froms = [a for w, a in instructions(dockerfile) if w == "FROM"]
    assert froms
    for f in froms:
        image = f.split()[0]
        image = re.sub(r"\$\{?(\w+)\}?", lambda m: args.get(m.group(1), m.group(0)), image)
        assert image == "python:3.11-slim", f"FROM {f!r} resolves to {image!r}"


def _torch_installs(commands: list[str]) -> list[str]:
    return [cmd for c in commands for cmd in re.split(r"&&|;", c)
            if "pip" in cmd and "install" in cmd and re.search(r"\btorch\b", cmd)]


def test_dockerfile_torch_is_2_13_0_from_the_cpu_index(dockerfile, install_script):
    """torch is installed once, by the server build stage's script, pinned to 2.13.0 and taken
    from the index the stage's TORCH_INDEX_URL names, whose default is the CPU index."""
    runs = [a for w, a in instructions(dockerfile) if w == "RUN"]
    script = _script_commands(install_script)
    torch_installs = _torch_installs(runs) + _torch_installs(script)
    assert torch_installs, f"no `pip install torch...` in any RUN or in {INSTALL_SCRIPT}"
    server_build = stage_named(dockerfile, BUILD_STAGES["server"])
    for cmd in torch_installs:
        toks = shlex.split(cmd)
        specs = [t for t in toks if re.match(r"^torch\b", t)]
        assert specs == ["torch==2.13.0"], f"torch must be pinned exactly: {cmd.strip()!r}"
        if "${TORCH_INDEX_URL:+--index-url" in cmd:      # the script: the stage's ARG decides
            assert stage_args(server_build).get("TORCH_INDEX_URL") == CPU_INDEX, \
                f"{BUILD_STAGES['server']} must set ARG TORCH_INDEX_URL={CPU_INDEX}"
        else:
            assert f"--index-url={CPU_INDEX}" in toks or (
                "--index-url" in toks and toks[toks.index("--index-url") + 1] == CPU_INDEX), \
                f"torch must come from the CPU index {CPU_INDEX}: {cmd.strip()!r}"
    # the client's stage gets no torch index: its script branch installs no torch
    assert "TORCH_INDEX_URL" not in stage_args(stage_named(dockerfile, BUILD_STAGES["client"]))
    # and nothing installs the project in editable mode or with its test extras
    for r in runs + script:
        assert not re.search(r"pip install[^&;]*\s-e\s", r), r
        assert "[test]" not in r and "[train]" not in r, r


def test_dockerfile_generates_grpc_code_at_build(dockerfile, install_script):
    """Each build stage runs the install script, which generates wire/v1/policy_pb2*.py with
    wire.v1.generate() (protoc into the torch-free wire package) before the non-editable
    install; tests/test_image_sets.py shows the generated modules importing from the result."""
    script = _script_commands(install_script)
    gen = [i for i, c in enumerate(script)
           if re.fullmatch(r"python -c ['\"]from wire\.v1 import generate; generate\(\)['\"]", c)]
    assert gen, f"{INSTALL_SCRIPT} must run `python -c 'from wire.v1 import generate; generate()'`"
    for name in ("policy_pb2.py", "policy_pb2_grpc.py"):
        assert f"test -f wire/v1/{name}" in script, f"{INSTALL_SCRIPT} should check {name}"
    reinstall = [i for i, c in enumerate(script)
                 if re.search(r"pip install --no-deps --force-reinstall \.$", c)]
    assert reinstall and reinstall[-1] > gen[0], "the project is re-installed after generation"
    for role, name in BUILD_STAGES.items():
        runs = [a for w, a in stage_named(dockerfile, name) if w == "RUN"]
        assert f"{INSTALL_SCRIPT} {role}" in runs, f"stage {name}: RUN {INSTALL_SCRIPT} {role}"
        copies = [copy_args(a) for w, a in stage_named(dockerfile, name) if w == "COPY"]
        assert any("protos" in srcs for _, srcs, _ in copies), f"stage {name} copies protos/"


def test_dockerfile_targets_server_last_and_client(dockerfile, final_stage, client_stage):
    names = [stage_name(s) for s in stages(dockerfile) if any(w == "FROM" for w, _ in s)]
    assert set(names) >= {"server-build", "client-build", "client", "server"}, names
    assert stage_name(final_stage) == "server", "a plain `docker build .` must give the server"
    # each runtime stage copies only its own build stage's venv, nothing else from a build
    for stage, build in ((final_stage, "server-build"), (client_stage, "client-build")):
        froms = [copy_args(a) for w, a in stage if w == "COPY"]
        froms = [(f["from"], srcs, dest) for f, srcs, dest in froms if "from" in f]
        assert froms == [(build, ["/opt/venv"], "/opt/venv")], froms
        assert image_env(stage)["PATH"].startswith("/opt/venv/bin:")


def test_dockerfile_client_runs_vldrive_sim_as_non_root(client_stage):
    assert exec_form(last(client_stage, "ENTRYPOINT")) == ["vldrive-sim"]
    user = last(client_stage, "USER")
    assert user is not None and not _user_is_root(user) and user.split(":", 1)[0] == "10001"
    # where the compose file's loadtest writes its report, owned by that user
    run = " ".join(a for w, a in client_stage if w == "RUN")
    assert "/reports" in run and "chown 10001:10001 /reports" in run
    assert image_env(client_stage)["MPLCONFIGDIR"] == "/tmp"
    assert not any(k.startswith("VLDRIVE_") for k in image_env(client_stage)), \
        "server settings have no place in the client image"


def test_dockerfile_runs_as_non_root_uid_10001(final_stage):
    user = last(final_stage, "USER")
    assert user is not None, "final stage has no USER: the server would run as root"
    assert not _user_is_root(user), f"USER {user!r} is root"
    assert user.split(":", 1)[0] == "10001"


def test_dockerfile_exposes_http_and_grpc(final_stage):
    ports = set()
    for w, a in final_stage:
        if w == "EXPOSE":
            ports |= {p.split("/")[0] for p in a.split()}
    assert {"8000", "50051"} <= ports, ports


def test_dockerfile_healthcheck_targets_readyz_without_curl(final_stage):
    cmd = _healthcheck_cmd(final_stage)
    assert cmd[0] in ("python", "python3") and cmd[1] == "-c", cmd
    assert "urllib" in cmd[2] and "http://127.0.0.1:8000/readyz" in cmd[2], cmd
    assert "curl" not in " ".join(cmd) and "wget" not in " ".join(cmd)


def test_dockerfile_entry_command_is_the_server(final_stage):
    assert image_command(final_stage) == SERVE_CMD
    assert last(final_stage, "STOPSIGNAL") == "SIGTERM"


def test_dockerfile_sets_threads_deliberately(final_stage):
    env = image_env(final_stage)
    assert int(env["OMP_NUM_THREADS"]) >= 1
    assert int(env["VLDRIVE_THREADS"]) >= 1
    assert env["OMP_NUM_THREADS"] == env["VLDRIVE_THREADS"]


def test_dockerignore_keeps_local_state_out(dockerfile):
    assert DOCKERIGNORE.is_file()
    entries = {ln.strip().rstrip("/") for ln in DOCKERIGNORE.read_text().splitlines()
               if ln.strip() and not ln.lstrip().startswith("#")}
    for must in (".venv", ".git", "runs", ".pytest_cache", "**/__pycache__", ".cache"):
        assert must in entries, f".dockerignore should exclude {must}"
    # what any image is built from must not be excluded (every COPY source from the context)
    patterns = dockerignore_patterns()
    sources = {src for w, a in instructions(dockerfile) if w == "COPY"
               for flags, srcs, _ in [copy_args(a)] if "from" not in flags for src in srcs}
    assert {"pyproject.toml", "README.md", "protos", "wire", "vldrive", "service", "apps",
            "sim", INSTALL_SCRIPT} <= sources, sources
    for needed in sources:
        assert not ignored(needed.strip("/"), patterns), f"{needed} is .dockerignore'd"
    # nor a stale local copy of the generated gRPC code
    for generated in ("wire/v1/policy_pb2.py", "wire/v1/policy_pb2_grpc.py", "wire/v1/policy_pb2.pyi"):
        assert ignored(generated, patterns), f".dockerignore should exclude {generated}"
    assert not ignored("wire/v1/__init__.py", patterns)


# --- the health-check command itself ----------------------------------------------------------

class _Readyz(BaseHTTPRequestHandler):
    status = 200

    def do_GET(self):  # noqa: N802
        code = type(self).status if self.path == "/readyz" else 404
        self.send_response(code)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *a):
        pass


def _run_healthcheck(cmd: list[str], port: int) -> int:
    argv = [sys.executable if a in ("python", "python3") and i == 0 else
            a.replace("127.0.0.1:8000", f"127.0.0.1:{port}") for i, a in enumerate(cmd)]
    return subprocess.run(argv, capture_output=True, timeout=30).returncode


def test_healthcheck_command_passes_on_200_and_fails_otherwise(final_stage):
    cmd = _healthcheck_cmd(final_stage)
    for status, healthy in ((200, True), (503, False)):
        handler = type("H", (_Readyz,), {"status": status})
        srv = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        t = threading.Thread(target=srv.serve_forever, daemon=True)
        t.start()
        try:
            rc = _run_healthcheck(cmd, srv.server_address[1])
        finally:
            srv.shutdown()
            srv.server_close()
        assert (rc == 0) is healthy, f"/readyz {status}: health check exit {rc}"
    assert _run_healthcheck(cmd, free_port()) != 0, "nothing listening must be unhealthy"


# --- docker-compose.yml -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def compose() -> dict:
    assert COMPOSE.is_file()
    return yaml.safe_load(COMPOSE.read_text())


def _ports(service: dict) -> set[tuple[str, str]]:
    out = set()
    for p in service.get("ports", []):
        if isinstance(p, dict):
            out.add((str(p.get("published")), str(p["target"])))
        else:
            parts = str(p).split(":")
            out.add((parts[-2] if len(parts) > 1 else "", parts[-1].split("/")[0]))
    return out


def _env(service: dict) -> dict:
    env = service.get("environment", {})
    if isinstance(env, list):
        env = dict((e.split("=", 1) + [None])[:2] for e in env)
    return env


def test_compose_services_and_default_profile(compose):
    services = compose["services"]
    assert set(services) == SERVICES
    assert "profiles" not in services["server"], "`docker compose up` must start the server"
    assert services["loadtest"]["profiles"] == ["loadtest"]
    # `docker compose up` / `--profile loadtest up` start what they did before the fleet
    default = {n for n, s in services.items() if "profiles" not in s}
    assert default == {"server"}
    for name in FLEET:
        assert set(services[name]["profiles"]) == {"fleet", "fleet-loadtest"}, name
    assert services["fleet-loadtest"]["profiles"] == ["fleet-loadtest"]


def test_compose_server(compose, final_stage):
    server = compose["services"]["server"]
    # the Dockerfile's server target, which is also its last stage (a plain build gives it)
    assert server["build"] in (".", {"context": "."}, {"context": ".", "target": "server"})
    assert stage_name(final_stage) == "server"
    assert {("8000", "8000"), ("50051", "50051")} <= _ports(server)
    assert server["restart"] == "unless-stopped"
    assert server["stop_grace_period"] == "30s"
    hc = server["healthcheck"]["test"]
    assert hc[0] == "CMD"
    assert hc[1:] == _healthcheck_cmd(final_stage), "compose health check must mirror the image's"
    assert any("/readyz" in part for part in hc)
    assert "command" not in server and "entrypoint" not in server  # the image's own command
    assert "user" not in server or not _user_is_root(str(server["user"]))


def test_compose_env_uses_vldrive_prefix_with_defaults(compose):
    for name, svc in compose["services"].items():
        if name in THIRD_PARTY:
            assert "environment" not in svc, name
            continue
        env = _env(svc)
        assert env, name
        for key in env:
            assert key.startswith("VLDRIVE_") or key in THREAD_VARS | OTHER_ALLOWED_ENV, f"{name}: {key}"
    server_env = _env(compose["services"]["server"])
    for key in ("VLDRIVE_PRESET", "VLDRIVE_DTYPE", "VLDRIVE_WORKERS", "VLDRIVE_THREADS"):
        assert re.fullmatch(r"\$\{" + key + r":-[^}]+\}", str(server_env[key])), \
            f"{key} should default via ${{{key}:-...}}: {server_env[key]!r}"
    for key in ("VLDRIVE_CHECKPOINT", "VLDRIVE_API_KEY", "VLDRIVE_ALLOW_UNAUTHENTICATED"):
        assert key in server_env and server_env[key] in (None, ""), key   # only when set


def test_compose_loadtest(compose, client_stage):
    svc = compose["services"]["loadtest"]
    server = compose["services"]["server"]
    # the client image (sim + wire, no torch), not the server's: its own target and tag
    assert svc["build"] == {"context": ".", "target": stage_name(client_stage)}
    assert svc["image"] != server["image"], "loadtest must not reuse the server's image tag"
    assert re.fullmatch(r"\$\{VLDRIVE_\w+:-[^}]+\}", svc["image"]), svc["image"]
    entry = svc.get("entrypoint", exec_form(last(client_stage, "ENTRYPOINT")))
    assert entry in (["vldrive-sim"], "vldrive-sim")
    cmd = svc["command"]
    cmd = shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]
    assert cmd[0] == "load"
    assert cmd[cmd.index("--url") + 1] == "${VLDRIVE_SIM_URL:-http://server:8000}"
    assert cmd[cmd.index("--report") + 1] == "/reports"
    assert svc["depends_on"] == {"server": {"condition": "service_healthy"}}
    assert any(str(v).split(":")[1] == "/reports" for v in svc["volumes"])
    assert str(_env(svc)["VLDRIVE_THREADS"]) == "1"          # co-located: one thread


def test_compose_fleet_replicas(compose, final_stage):
    services = compose["services"]
    server = services["server"]
    for name in REPLICAS:
        r = services[name]
        # the server's image and its own command (0.0.0.0:8000 / :50051), the journal by env
        assert r["image"] == server["image"] and r["build"] == {"context": ".", "target": "server"}
        assert "command" not in r and "entrypoint" not in r
        assert "ports" not in r, f"{name}: reached through the proxy only"
        env = _env(r)
        assert env["VLDRIVE_STATE_STORE"] == "redis://redis:6379/0"
        for key in ("VLDRIVE_PRESET", "VLDRIVE_DTYPE", "VLDRIVE_CHECKPOINT", "VLDRIVE_API_KEY"):
            assert env[key] == _env(server)[key], f"{name}: {key} differs from the server's"
        assert r["healthcheck"]["test"][1:] == _healthcheck_cmd(final_stage)
        assert r["depends_on"] == {"redis": {"condition": "service_healthy"}}
        assert r["stop_grace_period"] == "30s" and r["restart"] == "unless-stopped"
    # the replicas are one definition (a YAML anchor), not three copies that can drift
    assert services["replica-0"] == services["replica-1"] == services["replica-2"]


def test_compose_fleet_proxy_and_redis(compose):
    services = compose["services"]
    proxy, redis = services["proxy"], services["redis"]
    assert re.fullmatch(r"\$\{VLDRIVE_HAPROXY_IMAGE:-haproxy:2\.6\}", proxy["image"])
    assert "./deploy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro" in proxy["volumes"]
    assert (REPO / "deploy" / "haproxy.cfg").is_file()
    # REST and gRPC published on their own host ports (not the single server's 8000 / 50051)
    assert proxy["ports"] == ["${VLDRIVE_PROXY_HTTP_PORT:-8080}:8000",
                              "${VLDRIVE_PROXY_GRPC_PORT:-50052}:50051"]
    assert proxy["depends_on"] == {n: {"condition": "service_healthy"} for n in REPLICAS}
    assert proxy["stop_signal"] == "SIGUSR1"
    cmd = redis["command"]
    assert cmd[0] == "redis-server" and "ports" not in redis
    assert "redis-cli" in redis["healthcheck"]["test"]


def test_compose_fleet_loadtest_goes_through_the_proxy(compose):
    services = compose["services"]
    svc, single = services["fleet-loadtest"], services["loadtest"]
    assert svc["build"] == single["build"] and svc["image"] == single["image"]
    cmd = [str(c) for c in svc["command"]]
    assert cmd[0] == "load"
    assert cmd[cmd.index("--url") + 1] == "${VLDRIVE_FLEET_URL:-http://proxy:8000}"
    assert cmd[cmd.index("--report") + 1] == "/reports"
    assert svc["depends_on"] == {"proxy": {"condition": "service_started"}}
    assert str(_env(svc)["VLDRIVE_THREADS"]) == "1"


def test_compose_file_has_no_obsolete_version_key(compose):
    assert "version" not in compose


def test_docker_compose_config_accepts_the_file():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("VLDRIVE_")}
    r = subprocess.run([exe, "-f", "docker-compose.yml", "config"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load(r.stdout)
    assert set(cfg["services"]) == SERVICES
    server = cfg["services"]["server"]
    assert {("8000", "8000"), ("50051", "50051")} <= _ports(server)
    assert any("/readyz" in part for part in server["healthcheck"]["test"])
    assert _env(server)["VLDRIVE_PRESET"] == "vldrive-mini"
    assert cfg["services"]["loadtest"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert cfg["services"]["loadtest"]["profiles"] == ["loadtest"]
    assert cfg["services"]["loadtest"]["build"]["target"] == "client"
    assert server["build"].get("target", "server") == "server"
    assert cfg["services"]["loadtest"]["image"] != server["image"]
    for name in REPLICAS:
        assert _env(cfg["services"][name])["VLDRIVE_STATE_STORE"] == "redis://redis:6379/0"
    proxy = cfg["services"]["proxy"]
    assert _ports(proxy) == {("8080", "8000"), ("50052", "50051")}
    vols = [v["source"] if isinstance(v, dict) else str(v).split(":")[0]
            for v in proxy["volumes"]]
    assert str(REPO / "deploy" / "haproxy.cfg") in vols


# --- the image's entry command, outside Docker ------------------------------------------------

def _local_argv(image_cmd: list[str], http_port: int, grpc_port: int,
                workdir: Path) -> tuple[list[str], Path]:
    """The image command run from this environment, and the directory to run it in.

    The `vldrive` console script beside this interpreter when the project is installed (as in
    the image), run outside the checkout so that only installed packages import; otherwise
    `python -m apps.cli` from the repository root."""
    assert image_cmd[0] == "vldrive", image_cmd
    args = list(image_cmd[1:])
    args[args.index("--http-port") + 1] = str(http_port)
    args[args.index("--grpc-port") + 1] = str(grpc_port)
    script = Path(sys.executable).parent / "vldrive"
    if script.is_file():
        return [str(script), *args], workdir
    return [sys.executable, "-m", "apps.cli", *args], REPO


def test_image_entry_command_serves_and_drains_on_sigterm(final_stage, tmp_path):
    http_port, grpc_port = two_ports()
    argv, cwd = _local_argv(image_command(final_stage), http_port, grpc_port, tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("VLDRIVE_")}
    env.update({k: v for k, v in image_env(final_stage).items() if k != "PATH"})
    env["VLDRIVE_PRESET"] = "vldrive-tiny"
    # the image listens on 0.0.0.0: without a key it refuses to start, and says why
    r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "api_key: refusing to serve on 0.0.0.0 without an API key" in r.stderr, r.stderr
    env["VLDRIVE_API_KEY"] = "image-test-key"
    serve_then_sigterm(argv, cwd, env, http_port, grpc_port, tmp_path / "server.log")
