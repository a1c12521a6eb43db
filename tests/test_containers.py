"""Container deployment files: Dockerfile, .dockerignore, docker-compose.yml.

No Docker engine is needed. The files are parsed and checked for what the deployment relies on
(CPU torch pin, non-root user, health check on /readyz, the server command, ports, the
load-test profile); `docker-compose config` validates the compose file where that binary is
installed; and the image's entry command is started from this checkout's environment to show
that it really serves, becomes ready, and exits 0 on SIGTERM.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCKERFILE = REPO / "Dockerfile"
COMPOSE = REPO / "docker-compose.yml"
DOCKERIGNORE = REPO / ".dockerignore"

SERVE_CMD = ["vldrive", "serve", "--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
# environment variables a container may set that are not the server's own settings
THREAD_VARS = {"OMP_NUM_THREADS", "MKL_NUM_THREADS"}
OTHER_ALLOWED_ENV = {"MPLCONFIGDIR"}   # matplotlib cache dir for the non-root user


# --- Dockerfile parsing ---------------------------------------------------------------------

def _instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) per logical line: comments dropped, continuations joined."""
    out: list[tuple[str, str]] = []
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):        # comment lines inside a continuation
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        if buf.strip():
            word, _, rest = buf.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
        buf = ""
    if buf.strip():
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def _stages(text: str) -> list[list[tuple[str, str]]]:
    """Instructions grouped by build stage; global ARGs before the first FROM are stage 0's."""
    stages: list[list[tuple[str, str]]] = [[]]
    for ins in _instructions(text):
        if ins[0] == "FROM" and stages[-1] and any(i[0] == "FROM" for i in stages[-1]):
            stages.append([])
        stages[-1].append(ins)
    return stages


def _exec_form(args: str) -> list[str]:
    try:
        v = json.loads(args)
    except json.JSONDecodeError:
        pytest.fail(f"not exec (JSON array) form: {args!r}")
    assert isinstance(v, list) and all(isinstance(x, str) for x in v), args
    return v


def _env_pairs(args: str) -> dict[str, str]:
    toks = shlex.split(args)
    if len(toks) >= 2 and "=" not in toks[0]:          # legacy `ENV KEY value`
        return {toks[0]: " ".join(toks[1:])}
    return dict(t.split("=", 1) for t in toks)


@pytest.fixture(scope="module")
def dockerfile() -> str:
    assert DOCKERFILE.is_file(), "Dockerfile missing at the repository root"
    return DOCKERFILE.read_text()


@pytest.fixture(scope="module")
def final_stage(dockerfile) -> list[tuple[str, str]]:
    return _stages(dockerfile)[-1]


def _last(stage, word: str) -> str | None:
    vals = [a for w, a in stage if w == word]
    return vals[-1] if vals else None


def _image_command(final_stage) -> list[str]:
    entry = _last(final_stage, "ENTRYPOINT")
    cmd = _last(final_stage, "CMD")
    assert entry is not None and cmd is not None, "final stage needs ENTRYPOINT and CMD"
    return _exec_form(entry) + _exec_form(cmd)


def _image_env(final_stage) -> dict[str, str]:
    env: dict[str, str] = {}
    for w, a in final_stage:
        if w == "ENV":
            env.update(_env_pairs(a))
    return env


def _healthcheck_cmd(final_stage) -> list[str]:
    hc = _last(final_stage, "HEALTHCHECK")
    assert hc is not None, "final stage has no HEALTHCHECK"
    m = re.search(r"\bCMD\s+(\[.*\])\s*$", hc)
    assert m, f"HEALTHCHECK should use the exec form CMD [...]: {hc!r}"
    return _exec_form(m.group(1))


def _user_is_root(user: str) -> bool:
    name = user.split(":", 1)[0].strip()
    return name in ("", "root", "0")


# --- Dockerfile checks ------------------------------------------------------------------------

def test_dockerfile_base_image_is_python_311_slim(dockerfile):
    args = {}
    for w, a in _instructions(dockerfile):
        if w == "ARG" and "=" in a:
            k, v = a.split("=", 1)
            args[k.strip()] = v.strip().strip('"')
    froms = [a for w, a in _instructions(dockerfile) if w == "FROM"]
    assert froms
    for f in froms:
        image = f.split()[0]
        image = re.sub(r"\$\{?(\w+)\}?", lambda m: args.get(m.group(1), m.group(0)), image)
        assert image == "python:3.11-slim", f"FROM {f!r} resolves to {image!r}"


def test_dockerfile_torch_is_2_13_0_from_the_cpu_index(dockerfile):
    runs = [a for w, a in _instructions(dockerfile) if w == "RUN"]
    torch_installs = [cmd for r in runs for cmd in re.split(r"&&|;", r)
                      if "pip" in cmd and "install" in cmd and re.search(r"\btorch\b", cmd)]
    assert torch_installs, "no `pip install torch...` in any RUN"
    for cmd in torch_installs:
        toks = shlex.split(cmd)
        specs = [t for t in toks if re.match(r"^torch\b", t)]
        assert specs == ["torch==2.13.0"], f"torch must be pinned exactly: {cmd.strip()!r}"
        assert f"--index-url={CPU_INDEX}" in toks or (
            "--index-url" in toks and toks[toks.index("--index-url") + 1] == CPU_INDEX), \
            f"torch must come from the CPU index {CPU_INDEX}: {cmd.strip()!r}"
    # and nothing installs the project in editable mode or with its test extras
    for r in runs:
        assert not re.search(r"pip install[^&;]*\s-e\s", r), r
        assert "[test]" not in r, r


def test_dockerfile_generates_grpc_code_at_build(dockerfile):
    runs = " ".join(a for w, a in _instructions(dockerfile) if w == "RUN")
    runs = re.sub(r"\s+", " ", runs)
    assert ("python -m grpc_tools.protoc -I protos --python_out=. --grpc_python_out=. "
            "protos/vldrive/v1/policy.proto") in runs


def test_dockerfile_runs_as_non_root_uid_10001(final_stage):
    user = _last(final_stage, "USER")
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
    assert _image_command(final_stage) == SERVE_CMD
    assert _last(final_stage, "STOPSIGNAL") == "SIGTERM"


def test_dockerfile_sets_threads_deliberately(final_stage):
    env = _image_env(final_stage)
    assert int(env["OMP_NUM_THREADS"]) >= 1
    assert int(env["VLDRIVE_THREADS"]) >= 1
    assert env["OMP_NUM_THREADS"] == env["VLDRIVE_THREADS"]


def test_dockerignore_keeps_local_state_out():
    assert DOCKERIGNORE.is_file()
    entries = {ln.strip().rstrip("/") for ln in DOCKERIGNORE.read_text().splitlines()
               if ln.strip() and not ln.lstrip().startswith("#")}
    for must in (".venv", ".git", "runs", ".pytest_cache", "**/__pycache__"):
        assert must in entries, f".dockerignore should exclude {must}"
    # what the image is built from must not be excluded
    for needed in ("pyproject.toml", "README.md", "protos", "vldrive", "service"):
        assert needed not in entries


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
    assert _run_healthcheck(cmd, _free_port()) != 0, "nothing listening must be unhealthy"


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
    assert set(services) == {"server", "loadtest"}
    assert "profiles" not in services["server"], "`docker compose up` must start the server"
    assert services["loadtest"]["profiles"] == ["loadtest"]


def test_compose_server(compose, final_stage):
    server = compose["services"]["server"]
    assert server["build"] in (".", {"context": "."})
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
        env = _env(svc)
        assert env, name
        for key in env:
            assert key.startswith("VLDRIVE_") or key in THREAD_VARS | OTHER_ALLOWED_ENV, f"{name}: {key}"
    server_env = _env(compose["services"]["server"])
    for key in ("VLDRIVE_PRESET", "VLDRIVE_DTYPE", "VLDRIVE_WORKERS", "VLDRIVE_THREADS"):
        assert re.fullmatch(r"\$\{" + key + r":-[^}]+\}", str(server_env[key])), \
            f"{key} should default via ${{{key}:-...}}: {server_env[key]!r}"
    for key in ("VLDRIVE_CHECKPOINT", "VLDRIVE_API_KEY"):     # passed through only when set
        assert key in server_env


def test_compose_loadtest(compose):
    svc = compose["services"]["loadtest"]
    server = compose["services"]["server"]
    assert svc["image"] == server["image"], "loadtest runs the server's image"
    assert svc["entrypoint"] in (["vldrive-sim"], "vldrive-sim")
    cmd = svc["command"]
    cmd = shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]
    assert cmd[0] == "load"
    assert cmd[cmd.index("--url") + 1] == "${VLDRIVE_SIM_URL:-http://server:8000}"
    assert cmd[cmd.index("--report") + 1] == "/reports"
    assert svc["depends_on"] == {"server": {"condition": "service_healthy"}}
    assert any(str(v).split(":")[1] == "/reports" for v in svc["volumes"])
    assert str(_env(svc)["VLDRIVE_THREADS"]) == "1"          # co-located: one thread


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
    assert set(cfg["services"]) == {"server", "loadtest"}
    server = cfg["services"]["server"]
    assert {("8000", "8000"), ("50051", "50051")} <= _ports(server)
    assert any("/readyz" in part for part in server["healthcheck"]["test"])
    assert _env(server)["VLDRIVE_PRESET"] == "vldrive-mini"
    assert cfg["services"]["loadtest"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert cfg["services"]["loadtest"]["profiles"] == ["loadtest"]


# --- the image's entry command, outside Docker ------------------------------------------------

def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    http_port, grpc_port = _free_port(), _free_port()
    while grpc_port == http_port:
        grpc_port = _free_port()
    argv, cwd = _local_argv(_image_command(final_stage), http_port, grpc_port, tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("VLDRIVE_")}
    env.update({k: v for k, v in _image_env(final_stage).items() if k != "PATH"})
    env["VLDRIVE_PRESET"] = "vldrive-tiny"
    log = tmp_path / "server.log"

    def output() -> str:
        return log.read_text(errors="replace")[-4000:]

    with open(log, "wb") as logf:
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=logf, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            ready = False
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    pytest.fail(f"server exited early ({proc.returncode}):\n{output()}")
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/readyz",
                                                timeout=2) as r:
                        if r.status == 200:
                            ready = True
                            break
                except (urllib.error.URLError, ConnectionError, TimeoutError):
                    pass
                time.sleep(0.25)
            assert ready, f"/readyz not 200 within 60 s:\n{output()}"

            with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/livez", timeout=5) as r:
                assert r.status == 200
            with socket.create_connection(("127.0.0.1", grpc_port), timeout=5):
                pass                                        # gRPC listens on --grpc-port

            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pytest.fail(f"server did not exit within 20 s of SIGTERM:\n{output()}")
            assert rc == 0, f"exit status {rc} after SIGTERM:\n{output()}"
        finally:
            # the server runs in its own process group: take down whatever is left of it
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            if proc.poll() is None:
                proc.wait(timeout=10)
