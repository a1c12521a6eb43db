"""`make serve` — the README's main command — serves REST and gRPC, ready within 60 s, and
drains on SIGTERM."""
import json
import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url, timeout=2.0):
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_make_serve_ready_within_60s_and_drains_on_sigterm():
    http, grpc_port = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("VLDRIVE_")}
    proc = subprocess.Popen(["make", "-s", "serve", f"HTTP_PORT={http}", f"GRPC_PORT={grpc_port}"],
                            cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        t0 = time.monotonic()
        status = None
        while time.monotonic() - t0 < 60:
            try:
                status, body = get(f"http://localhost:{http}/readyz")
                if status == 200:
                    break
            except (urllib.error.URLError, ConnectionError, OSError):
                pass
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.25)
        assert status == 200, "not ready within 60 s"
        assert body["preset"] == "vldrive-mini"           # the shipped default model
        status, model = get(f"http://localhost:{http}/v1/model")
        assert status == 200 and model["preset"] == "vldrive-mini"
        # the committed default model, not random weights
        assert model["checkpoint"] == "vldrive-mini"          # its name, not the server's path
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as ch:
            h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""),
                                                     timeout=5)
            assert h.status == health_pb2.HealthCheckResponse.SERVING
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
        out = proc.stdout.read().decode()
        assert "draining" in out and "drained" in out, out
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_checkpoint_none_serves_the_preset_not_the_default_checkpoint():
    from service.engine import model_info
    from service.server import build_engine
    from service.settings import ServerSettings
    eng = build_engine(ServerSettings(checkpoint="none", preset="vldrive-tiny", warmup=False,
                                      workers=1, threads=1, fast_encoder=False))
    assert eng.model.cfg.name == "vldrive-tiny"
    assert model_info(eng)["checkpoint"] is None and model_info(eng)["preset"] == "vldrive-tiny"
