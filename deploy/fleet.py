"""The fleet topology with real processes on this machine: redis-server (the session journal),
N `vldrive serve` replicas and HAProxy in front of them, everything on 127.0.0.1.

    python -m deploy.fleet up --replicas 3                 # until Ctrl-C; prints the URLs
    python -m deploy.fleet haproxy-config -o deploy/haproxy.cfg   # the compose topology's config

From Python (tests, benchmarks):

    with Fleet(replicas=3, run_dir=tmp) as fleet:          # started, every replica UP
        Client(fleet.rest_url) ...; Client(fleet.grpc_target, transport="grpc") ...
        fleet.kill(1)                                      # kill -9
        fleet.restart(1)                                   # same ports, waits until UP

The HAProxy configuration is rendered from deploy/haproxy.cfg.template, the same template the
committed deploy/haproxy.cfg (docker-compose.yml) comes from; why each setting is what it is
is written there. Every process is a child of the one that built the Fleet, started with
PR_SET_PDEATHSIG (`setpriv --pdeathsig KILL`: it dies with the thread that started it, even
on kill -9 — start and restart replicas from a thread that outlives them) and stopped by
`stop()`.

Standard library only: no torch here (the replicas import it, this module does not).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TEMPLATE = Path(__file__).resolve().parent / "haproxy.cfg.template"
COMPOSE_CONFIG = Path(__file__).resolve().parent / "haproxy.cfg"

# Health checks: a dead or draining replica is out within ~fall × fastinter after its first
# failed check (a killed one at its first refused connection: observe layer4), back after
# rise × fastinter of good ones.
CHECKS = {"inter": "250ms", "fastinter": "100ms", "downinter": "250ms", "fall": 2, "rise": 2}
# L7 retries need the whole request in one buffer: a step of the default sensor sizes with
# JPEG cameras is well under this; raw-image steps of the larger presets are not retried by the
# proxy (the SDK retries them)
BUFSIZE = 1 << 20

@dataclass(frozen=True)
class Server:
    """One replica as the proxy sees it."""
    name: str
    id: int
    host: str
    http_port: int
    grpc_port: int


def render_haproxy(servers: list[Server], rest_bind: str, grpc_bind: str, *,
                   stats_socket: str | None = None, resolvers: str | None = None,
                   checks: dict | None = None, bufsize: int = BUFSIZE) -> str:
    """The HAProxy configuration for these servers (deploy/haproxy.cfg.template)."""
    ck = {**CHECKS, **(checks or {})}
    dns = f" resolvers {resolvers} init-addr last,libc,none" if resolvers else ""
    rest = "".join(f"    server {s.name} {s.host}:{s.http_port} id {s.id} check{dns}\n"
                   for s in servers)
    # gRPC servers speak h2c; their health check is the same process's /readyz on its HTTP
    # port over HTTP/1.1 (the engine's readiness is one flag behind both transports: drain
    # turns /readyz 503 and gRPC health NOT_SERVING together)
    grpc = "".join(f"    server {s.name} {s.host}:{s.grpc_port} id {s.id} proto h2 check "
                   f"port {s.http_port} check-proto h1{dns}\n" for s in servers)
    global_extra = f"    stats socket {stats_socket} mode 600 level admin\n" if stats_socket else ""
    res = ""
    if resolvers:
        # Docker's embedded DNS: a replica container that comes back with a new address is
        # found again instead of staying DOWN at its old one
        res = (f"resolvers {resolvers}\n    nameserver dns 127.0.0.11:53\n"
               "    hold valid 1s\n    accepted_payload_size 8192\n\n")
    text = TEMPLATE.read_text().format(
        bufsize=bufsize, global_extra=global_extra, resolvers=res, rest_bind=rest_bind,
        grpc_bind=grpc_bind, rest_servers=rest, grpc_servers=grpc, **ck)
    return text


def compose_haproxy(replicas: int = 3) -> str:
    """The rendering committed as deploy/haproxy.cfg for docker-compose.yml: services
    replica-0 … replica-{n-1} on the image's ports, the proxy on the same ports."""
    servers = [Server(f"replica-{i}", i + 1, f"replica-{i}", 8000, 50051) for i in range(replicas)]
    return render_haproxy(servers, ":8000", ":50051", resolvers="docker")


# ================================================================================ processes
def tool(name: str) -> str | None:
    """The path of a system tool (Debian puts haproxy in /usr/sbin, off a user's PATH)."""
    found = shutil.which(name)
    if found:
        return found
    for d in ("/usr/sbin", "/usr/bin", "/usr/local/sbin", "/usr/local/bin"):
        if os.access(f"{d}/{name}", os.X_OK):
            return f"{d}/{name}"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _with_parent_death(argv: list[str]) -> list[str]:
    """argv run so that the child gets SIGKILL when the thread that started it dies (util-linux
    `setpriv --pdeathsig`, which sets PR_SET_PDEATHSIG and execs). Not a Python preexec_fn:
    that forces a plain fork(), whose child runs gRPC's fork handlers while this process's gRPC
    threads are busy (a vehicle's channel), and aborts."""
    setpriv = tool("setpriv")
    return [setpriv, "--pdeathsig", "KILL", "--", *argv] if setpriv else argv


def _spawn(argv: list[str], log_path: Path, env: dict | None = None,
           cwd: Path | None = None) -> subprocess.Popen:
    log = open(log_path, "ab")
    try:
        return subprocess.Popen(_with_parent_death(argv), stdout=log, stderr=subprocess.STDOUT,
                                env=env, cwd=cwd)
    finally:
        log.close()


def _stop(proc: subprocess.Popen | None, sig=signal.SIGTERM, grace_s: float = 15.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def _http_status(url: str, timeout: float = 1.0) -> int | None:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code
    except (OSError, ValueError):
        return None


def redis_command(port: int, *args: str, host: str = "127.0.0.1", timeout: float = 2.0) -> bytes:
    """One command over RESP, the raw reply (enough for PING / INFO / DBSIZE)."""
    req = f"*{len(args)}\r\n".encode() + b"".join(
        f"${len(a.encode())}\r\n".encode() + a.encode() + b"\r\n" for a in args)
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.sendall(req)
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
            if data.startswith((b"+", b"-", b":")) and data.endswith(b"\r\n"):
                break
            if data.startswith(b"$"):
                head, _, rest = data.partition(b"\r\n")
                n = int(head[1:])
                if n < 0 or len(rest) >= n + 2:
                    break
        return data


def redis_info(port: int, section: str = "stats") -> dict[str, str]:
    raw = redis_command(port, "INFO", section).decode()
    out = {}
    for line in raw.splitlines()[1:]:
        if ":" in line and not line.startswith("#"):
            k, v = line.split(":", 1)
            out[k] = v
    return out


@dataclass
class Replica:
    name: str
    id: int
    http_port: int
    grpc_port: int
    log_path: Path
    proc: subprocess.Popen | None = None
    starts: int = 0

    @property
    def server(self) -> Server:
        return Server(self.name, self.id, "127.0.0.1", self.http_port, self.grpc_port)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class Fleet:
    """redis-server + `replicas` × `vldrive serve` + HAProxy, on loopback.

    journal: start redis and pass `--state-store redis://…` to every replica (off: the
    replicas run alone, sessions die with their replica: the baseline of bench/failover.py).
    serve_args: extra `vldrive serve` flags (after the fleet's own)."""
    replicas: int = 3
    run_dir: Path | None = None
    preset: str = "vldrive-tiny"
    checkpoint: str = "none"
    workers: int = 1
    threads: int = 1
    warmup: bool = False
    journal: bool = True
    serve_args: tuple = ()
    rest_port: int = 0                   # the proxy's ports; 0 = a free one
    grpc_port: int = 0
    start_timeout_s: float = 180.0
    python: str = sys.executable
    nodes: list[Replica] = field(default_factory=list)
    redis: subprocess.Popen | None = None
    proxy: subprocess.Popen | None = None
    redis_port: int = 0

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "Fleet":
        for name in ("haproxy",) + (("redis-server",) if self.journal else ()):
            if tool(name) is None:
                raise RuntimeError(f"{name}: not installed (scripts/ensure-test-tools.sh "
                                   f"installs it: apt-get install haproxy redis-server)")
        if self.run_dir is None:
            self.run_dir = Path(tempfile.mkdtemp(prefix="vldrive-fleet-"))
        self.run_dir = Path(self.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.rest_port = self.rest_port or free_port()
        self.grpc_port = self.grpc_port or free_port()
        try:
            if self.journal:
                self._start_redis()
            self.nodes = [Replica(f"r{i}", i + 1, free_port(), free_port(),
                                  self.run_dir / f"replica-{i}.log")
                          for i in range(self.replicas)]
            for r in self.nodes:                  # all load at once, then wait for each
                self._spawn_replica(r)
            for r in self.nodes:
                self._wait_ready(r)
            self._start_proxy()
            self.wait_servers("UP")
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        # the proxy first (no new requests), then the replicas drain, then the journal
        _stop(self.proxy, signal.SIGUSR1, 5.0)           # SIGUSR1: HAProxy's soft stop
        for r in self.nodes:
            if r.alive:
                r.proc.send_signal(signal.SIGTERM)
        for r in self.nodes:
            _stop(r.proc)
        _stop(self.redis)

    def __enter__(self) -> "Fleet":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---------------------------------------------------------------- addresses
    @property
    def rest_url(self) -> str:
        return f"http://127.0.0.1:{self.rest_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def redis_url(self) -> str:
        return f"redis://127.0.0.1:{self.redis_port}/0"

    @property
    def config_path(self) -> Path:
        return self.run_dir / "haproxy.cfg"

    @property
    def stats_socket(self) -> Path:
        return self.run_dir / "haproxy.sock"

    @property
    def proxy_log(self) -> Path:
        return self.run_dir / "haproxy.log"

    # ---------------------------------------------------------------- redis
    def _start_redis(self) -> None:
        self.redis_port = free_port()
        self.redis = _spawn([tool("redis-server"), "--port", str(self.redis_port),
                             "--bind", "127.0.0.1",
                             "--save", "", "--appendonly", "no", "--dir", str(self.run_dir),
                             "--daemonize", "no", "--loglevel", "warning"],
                            self.run_dir / "redis.log")
        end = time.monotonic() + 10
        while time.monotonic() < end:
            if self.redis.poll() is not None:
                raise RuntimeError(f"redis-server exited {self.redis.returncode}: "
                                   f"{(self.run_dir / 'redis.log').read_text()[-2000:]}")
            with contextlib.suppress(OSError):
                if redis_command(self.redis_port, "PING").startswith(b"+PONG"):
                    return
            time.sleep(0.05)
        raise RuntimeError("redis-server: no PONG within 10 s")

    # ---------------------------------------------------------------- replicas
    def replica_argv(self, r: Replica) -> list[str]:
        argv = [self.python, "-m", "apps.cli", "serve", "--host", "127.0.0.1",
                "--http-port", str(r.http_port), "--grpc-port", str(r.grpc_port),
                "--preset", self.preset, "--checkpoint", self.checkpoint,
                "--workers", str(self.workers), "--threads", str(self.threads),
                "--warmup" if self.warmup else "--no-warmup"]
        if self.journal:
            argv += ["--state-store", self.redis_url]
        return argv + [str(a) for a in self.serve_args]

    def _replica_env(self) -> dict:
        env = {k: v for k, v in os.environ.items() if not k.startswith("VLDRIVE_")}
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        env.update(OMP_NUM_THREADS=str(self.threads), MKL_NUM_THREADS=str(self.threads),
                   OMP_WAIT_POLICY="PASSIVE", PYTHONUNBUFFERED="1")
        return env

    def _spawn_replica(self, r: Replica) -> None:
        r.starts += 1
        with open(r.log_path, "a") as f:
            f.write(f"--- start {r.starts}: {' '.join(self.replica_argv(r))}\n")
        r.proc = _spawn(self.replica_argv(r), r.log_path, self._replica_env(), REPO)

    def _wait_ready(self, r: Replica, timeout: float | None = None) -> None:
        end = time.monotonic() + (timeout or self.start_timeout_s)
        url = f"http://127.0.0.1:{r.http_port}/readyz"
        while time.monotonic() < end:
            if not r.alive:
                raise RuntimeError(f"replica {r.name} exited {r.proc.returncode}: "
                                   f"{r.log_path.read_text()[-3000:]}")
            if _http_status(url) == 200:
                return
            time.sleep(0.1)
        raise RuntimeError(f"replica {r.name}: not ready within {timeout or self.start_timeout_s} s")

    def kill(self, i: int) -> None:
        """kill -9 replica i (no drain, no goodbye: what a crash or an OOM kill does)."""
        r = self.nodes[i]
        r.proc.send_signal(signal.SIGKILL)
        r.proc.wait(10)

    def terminate(self, i: int, grace_s: float = 30.0) -> int:
        """SIGTERM replica i (it drains) and wait for it to exit; its exit status."""
        r = self.nodes[i]
        _stop(r.proc, signal.SIGTERM, grace_s)
        return r.proc.returncode

    def restart(self, i: int, wait: bool = True) -> None:
        """Start replica i again on its ports (stopped or killed before); with wait, until the
        proxy has it UP again."""
        r = self.nodes[i]
        if r.alive:
            raise RuntimeError(f"replica {r.name} is still running")
        self._spawn_replica(r)
        if wait:
            self._wait_ready(r)
            self.wait_servers("UP", names=[r.name])

    # ---------------------------------------------------------------- proxy
    def _start_proxy(self) -> None:
        cfg = render_haproxy([r.server for r in self.nodes], f"127.0.0.1:{self.rest_port}",
                             f"127.0.0.1:{self.grpc_port}", stats_socket=str(self.stats_socket))
        self.config_path.write_text(cfg)
        check = subprocess.run([tool("haproxy"), "-c", "-q", "-f", str(self.config_path)],
                               capture_output=True, text=True, timeout=30)
        if check.returncode != 0:
            raise RuntimeError(f"haproxy -c: {check.stdout}{check.stderr}")
        self.proxy = _spawn([tool("haproxy"), "-db", "-f", str(self.config_path)], self.proxy_log)

    def proxy_command(self, command: str) -> str:
        """A command on HAProxy's stats socket (`show stat`, `show servers state`, ...)."""
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(2.0)
            s.connect(str(self.stats_socket))
            s.sendall(command.encode() + b"\n")
            out = b""
            while chunk := s.recv(65536):
                out += chunk
        return out.decode()

    def proxy_stats(self) -> list[dict]:
        """`show stat` as dicts (pxname, svname, status, wretr, wredis, hrsp_5xx, ...)."""
        lines = [ln for ln in self.proxy_command("show stat").splitlines() if ln]
        head = lines[0].lstrip("# ").split(",")
        return [dict(zip(head, ln.split(","))) for ln in lines[1:]]

    def server_states(self) -> dict[tuple[str, str], str]:
        """(backend, server) → "UP" | "DOWN" | "MAINT" ... (transitional "UP 1/2" → "UP")."""
        out = {}
        for row in self.proxy_stats():
            if row["svname"] not in ("FRONTEND", "BACKEND"):
                out[(row["pxname"], row["svname"])] = row["status"].split(" ")[0]
        return out

    def wait_servers(self, state: str, names: list[str] | None = None,
                     timeout: float = 30.0) -> float:
        """Until every named server (all by default) is in `state` in both backends; the
        seconds it took."""
        t0 = time.monotonic()
        names = names or [r.name for r in self.nodes]
        end = t0 + timeout
        last = None
        while time.monotonic() < end:
            if self.proxy is not None and self.proxy.poll() is not None:
                raise RuntimeError(f"haproxy exited {self.proxy.returncode}: "
                                   f"{self.proxy_log.read_text()[-3000:]}")
            with contextlib.suppress(OSError):
                last = self.server_states()
                if all(last.get((be, n)) == state for n in names
                       for be in ("rest_replicas", "grpc_replicas")):
                    return time.monotonic() - t0
            time.sleep(0.05)
        raise RuntimeError(f"proxy: servers {names} not {state} within {timeout} s: {last}")

    def proxy_log_lines(self) -> list[dict]:
        """The proxy's request log (LOG_FORMAT) as dicts."""
        out = []
        if not self.proxy_log.exists():
            return out
        for line in self.proxy_log.read_text(errors="replace").splitlines():
            if "fleet fe=" in line:
                out.append(dict(kv.split("=", 1) for kv in line.split("fleet ", 1)[1].split()
                                if "=" in kv))
        return out

    def redis_info(self, section: str = "stats") -> dict[str, str]:
        return redis_info(self.redis_port, section)


def retried(entry: dict) -> int:
    """Retries of one proxy log entry (its `rc` field; "+" means it was redispatched)."""
    return int(re.sub(r"\D", "", entry.get("rc", "0")) or 0)


# ================================================================================ CLI
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.fleet", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="start redis + replicas + HAProxy and wait for Ctrl-C")
    up.add_argument("--replicas", type=int, default=3)
    up.add_argument("--preset", default="vldrive-tiny")
    up.add_argument("--checkpoint", default="none",
                    help="`none`: the preset with random weights (seed 0); a directory: that model")
    up.add_argument("--workers", type=int, default=1)
    up.add_argument("--threads", type=int, default=1)
    up.add_argument("--rest-port", type=int, default=8080)
    up.add_argument("--grpc-port", type=int, default=50080)
    up.add_argument("--run-dir", type=Path, default=None, help="config, logs, stats socket")
    up.add_argument("--no-journal", dest="journal", action="store_false",
                    help="no redis, replicas without --state-store (sessions die with them)")
    up.add_argument("serve_args", nargs=argparse.REMAINDER,
                    help="after `--`: extra `vldrive serve` flags for every replica")
    cfg = sub.add_parser("haproxy-config", help="print (or write) the compose HAProxy config")
    cfg.add_argument("--replicas", type=int, default=3)
    cfg.add_argument("-o", "--output", type=Path, default=None)
    args = p.parse_args(argv)

    if args.cmd == "haproxy-config":
        text = compose_haproxy(args.replicas)
        if args.output:
            args.output.write_text(text)
        else:
            sys.stdout.write(text)
        return 0

    extra = tuple(a for a in args.serve_args if a != "--")
    fleet = Fleet(replicas=args.replicas, run_dir=args.run_dir, preset=args.preset,
                  checkpoint=args.checkpoint, workers=args.workers, threads=args.threads,
                  journal=args.journal, serve_args=extra, rest_port=args.rest_port,
                  grpc_port=args.grpc_port, warmup=True)
    stop = {"now": False}

    def on_signal(*_):
        stop["now"] = True
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with fleet:
        print(f"fleet up: REST {fleet.rest_url}  gRPC {fleet.grpc_target}"
              + (f"  journal {fleet.redis_url}" if fleet.journal else "  (no journal)"), flush=True)
        for r in fleet.nodes:
            print(f"  {r.name}: pid {r.proc.pid}  http 127.0.0.1:{r.http_port}  "
                  f"grpc 127.0.0.1:{r.grpc_port}  log {r.log_path}", flush=True)
        print(f"  haproxy: config {fleet.config_path}  log {fleet.proxy_log}  "
              f"stats socket {fleet.stats_socket}", flush=True)
        while not stop["now"]:
            time.sleep(0.2)
            for r in fleet.nodes:
                if r.proc.poll() is not None:
                    print(f"  {r.name} exited {r.proc.returncode}; restarting", flush=True)
                    fleet.restart(r.id - 1, wait=False)
        print("stopping", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
