"""The SDK through a replica restart (issue 12): a real server process with the journal on is
killed between two steps and a new one started on the same port and Redis; the SDK's step
retries through the connection loss and gets its answer once — on both transports."""
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from redis_helpers import free_port, redis_server  # noqa: F401  (the fixture)
from service_helpers import arrays

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def serve(redis_url, http, grpc_port):
    env = {**os.environ, "PYTHONPATH": ROOT, "VLDRIVE_STATE_STORE": redis_url}
    return subprocess.Popen(
        [sys.executable, "-m", "apps.cli", "serve", "--preset", "vldrive-tiny",
         "--checkpoint", "none", "--host", "127.0.0.1", "--http-port", str(http),
         "--grpc-port", str(grpc_port), "--workers", "1", "--threads", "1", "--no-warmup",
         "--log-level", "warning"], cwd=ROOT, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_ready(client, proc, timeout=120):
    end = time.monotonic() + timeout
    while not client.ready():
        assert proc.poll() is None, "server exited"
        assert time.monotonic() < end, "server not ready"
        time.sleep(0.2)


def frame(t):
    from sim.client import Frame
    cams, pts = arrays(t)
    return Frame(cameras=cams, lidar=pts, speed=3.0)


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_sdk_step_retries_through_a_replica_restart(redis_server, transport):
    from sim.client import Client, TransportError
    http, grpc_port = free_port(), free_port()
    url = f"http://127.0.0.1:{http}" if transport == "rest" else f"127.0.0.1:{grpc_port}"
    proc = serve(redis_server.url, http, grpc_port)
    procs = [proc]
    try:
        with Client(url, transport, image_format="raw", retries=12, retry_backoff_s=0.25) as c:
            wait_ready(c, proc)
            spec = c.model_info().sensor_spec
            assert spec is not None
            sid = c.create_session("Turn left at the next intersection.").session_id
            seen = []
            if transport == "rest":
                c._http.event_hooks["request"] = [lambda rq: seen.append(
                    (rq.url.path, rq.headers.get("x-session-id")))]
            else:
                seen.append(("md", dict(c._md_for(sid)).get("x-session-id")))
            r0 = c.step(sid, 0, frame(0))
            c.get_session(sid)
            assert seen and all(h == sid for _, h in seen)     # the proxy's hash key
            proc.send_signal(signal.SIGKILL)                 # the replica dies
            proc.wait(10)
            # a new replica on the same address and Redis, up only after a while
            threading.Timer(1.0, lambda: procs.append(serve(redis_server.url, http,
                                                            grpc_port))).start()
            with Client(url, transport, image_format="raw", retries=0) as once:
                with pytest.raises(TransportError):
                    once.step(sid, 1, frame(1))              # no retries: the loss shows
            r1 = c.step(sid, 1, frame(1))                    # retried until the new one answers
            assert (r0.frame_index, r1.frame_index) == (0, 1)
            s = c.get_session(sid)
            assert (s.frames_seen, s.last_frame_index) == (2, 1)   # applied once
            again = c.step(sid, 1, frame(1))                 # a retry of an applied step
            assert np.array_equal(again.waypoints, r1.waypoints)
            assert c.get_session(sid).frames_seen == 2
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
