"""Load generator (sim/load.py, sim/report.py, sim/cli.py): a short replay run over each
transport whose report adds up; the coordinated-omission test against a deliberately slow
server; knee detection; the CLI and a torch-free import."""
import io
import json
import math
import socket
import subprocess
import sys
import threading
import time
import uuid
from concurrent import futures
from pathlib import Path

import grpc
import pytest

from sim.load import LoadConfig, LoadStep, parse_ramp, parse_url, run_load
from sim.report import LoadReport, StepSamples, find_knee, is_saturated, summarise
from wire import jsonmap
from wire.v1 import policy_pb2 as pb
from wire.v1 import policy_pb2_grpc as pb_grpc

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- servers
@pytest.fixture(scope="module")
def engine():
    from service_helpers import make_engine
    eng = make_engine(max_batch=8)
    yield eng
    eng.stop()


@pytest.fixture(scope="module")
def rest_url(engine):
    import uvicorn
    from service.rest import create_app

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(engine), log_level="warning"))
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    t = time.monotonic()
    while not server.started:
        assert time.monotonic() - t < 20, "uvicorn did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    th.join(10)
    sock.close()


@pytest.fixture(scope="module")
def grpc_url(engine):
    from service.grpc_server import build_server
    server, port, _ = build_server(engine, "127.0.0.1:0")
    server.start()
    yield f"127.0.0.1:{port}"
    server.stop(0)


TINY_SPEC = {"cameras": {n: {"width": 32, "height": 24, "channels": 3}
                         for n in ("front", "left", "right", "rear")},
             "lidar": {"max_points": 1000, "x_range": [-28, 28], "y_range": [-28, 28]}}


class SlowPolicy(pb_grpc.PolicyServicer):
    """A fake server: every step takes `service_s`, one at a time per session."""

    def __init__(self, service_s: float):
        self.service_s = service_s
        self.steps = 0

    def GetModel(self, request, context):
        return pb.ModelInfo(preset="fake", dtype="fp32",
                            sensor_spec=jsonmap.from_dict(json.loads(json.dumps(TINY_SPEC)),
                                                          pb.SensorSpec),
                            limits=pb.Limits(max_sessions=1000))

    def CreateSession(self, request, context):
        return pb.Session(session_id=uuid.uuid4().hex, last_frame_index=-1)

    def CloseSession(self, request, context):
        return pb.CloseSessionResponse(session_id=request.session_id, closed=True)

    def Step(self, request, context):
        time.sleep(self.service_s)
        self.steps += 1
        ms = self.service_s * 1000
        return pb.StepResponse(session_id=request.session_id, frame_index=request.frame_index,
                               batch_size=1, timings=pb.Timings(queue_ms=0.0, model_ms=ms,
                                                                total_ms=ms))


@pytest.fixture(scope="module")
def slow_url():
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=16))
    pb_grpc.add_PolicyServicer_to_server(SlowPolicy(0.3), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield f"127.0.0.1:{port}"
    server.stop(0)


def _load(url, transport, steps, **kw):
    kw.setdefault("frames", 4)
    kw.setdefault("frames_from", "synthetic")
    kw.setdefault("lidar_points", 1000)
    kw.setdefault("progress", False)
    cfg = LoadConfig(url=url, transport=transport, steps=steps, **kw)
    return run_load(cfg, out=io.StringIO())


def _adds_up(s):
    assert s["sent"] == s["ok"] + sum(s["errors"].values()), s
    assert s["offered_frames"] == s["sent"] + sum(s["not_sent"].values()), s
    assert s["ok"] <= s["sent"]
    assert s["ok_in_window"] <= s["ok"]
    assert s["goodput_frames"] <= s["ok"]


# ---------------------------------------------------------------------------- 1: real server
@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_short_replay_run_report_adds_up(transport, rest_url, grpc_url, tmp_path):
    url = rest_url if transport == "rest" else grpc_url
    rep = _load(url, transport, [LoadStep(4, 5.0, 3.0)], churn_per_s=1.5, drain_s=3.0)
    assert len(rep.steps) == 1
    s = rep.steps[0]
    _adds_up(s)
    assert abs(s["offered_frames"] - 4 * 5 * 3) <= 4           # vehicles x rate x duration
    assert s["nominal_fps"] == 20.0
    assert s["ok"] >= 0.9 * s["offered_frames"], s              # the tiny model keeps up
    assert s["latency_ms"]["n"] == s["ok"]
    assert s["latency_ms"]["p50"] <= s["latency_ms"]["p99"] <= s["latency_ms"]["p99.9"]
    assert "queue_p50_ms" in s["server_ms"] and "model_p50_ms" in s["server_ms"]
    ss = s["sessions"]
    assert ss["churned"] >= 3
    assert ss["opened"] == 4 + ss["churned"] and ss["closed"] == ss["opened"]

    paths = rep.write(tmp_path / "rep")
    doc = json.loads(paths["json"].read_text())
    assert doc["steps"][0]["sent"] == s["sent"] and doc["config"]["transport"] == transport
    assert "no coordinated omission" in doc["semantics"]
    md = paths["markdown"].read_text()
    assert "| step |" in md and "p99.9" in md and "load.png" in md
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"
    assert "p99.9" in rep.table()


def test_closed_mode_drives_simulated_vehicles(rest_url):
    """Closed mode: a VehicleSim per vehicle, the answers' controls applied, same accounting."""
    pytest.importorskip("sim.drive")
    rep = _load(rest_url, "rest", [LoadStep(2, 5.0, 2.0)], mode="closed",
                scenarios=["highway-follow"], drain_s=2.0)
    s = rep.steps[0]
    _adds_up(s)
    assert rep.config["mode"] == "closed" and s["ok"] >= 0.9 * s["offered_frames"], s


def test_replay_over_the_sdks_httpx_pool(rest_url):
    """--http-client httpx: the same run through the SDK's httpx pool instead of the lanes."""
    rep = _load(rest_url, "rest", [LoadStep(2, 5.0, 1.5)], drain_s=2.0, http_client="httpx")
    s = rep.steps[0]
    _adds_up(s)
    assert rep.config["http_client"] == "httpx" and s["ok"] >= 0.9 * s["offered_frames"], s


# ---------------------------------------------------------------------------- SDK fast path
def _sensors(spec=TINY_SPEC):
    from sim.load import encode_sensors, synthetic_frames
    return encode_sensors(synthetic_frames(spec, 1, lidar_points=200)[0])


def _header(sid, k):
    from sim.load import frame_header
    return frame_header(sid, k, 0.1 * k, None, None, 0.0)


def _typed(loop, call):
    """→ (exception type name, code, field, http_status) of what `call()` raises."""
    from sim.client import VLDriveError
    try:
        loop.run_until_complete(call())
    except VLDriveError as e:
        return type(e).__name__, e.code, e.field, e.http_status
    raise AssertionError("no error raised")


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_step_fast_gives_the_sdks_results_and_errors(transport, rest_url, grpc_url):
    """AsyncClient.step_fast (sensors encoded once + a per-frame header, never joined over
    REST) answers with the SDK's StepResult, and fails with the same typed errors as the
    SDK's ordinary path (httpx / the gRPC stub): a stale frame index is FAILED_PRECONDITION
    naming frame_index (HTTP 409), an unknown session NOT_FOUND."""
    import asyncio

    from sim.client import AsyncClient, FailedPrecondition, NotFound, StepResult
    url = rest_url if transport == "rest" else grpc_url
    loop = asyncio.new_event_loop()
    asyncio.set_event_loop(loop)
    c = AsyncClient(url, transport, timeout=30.0)
    try:
        prefix = _sensors(loop.run_until_complete(c.model_info()).sensor_spec)
        sid = loop.run_until_complete(c.create_session("Turn left.")).session_id
        lanes = (0, None) if transport == "rest" else (None,)
        k = 10                           # frame 0 is never applied: a stale index (a retried
        #                                  applied one would be answered again)
        for lane in lanes:
            r = loop.run_until_complete(c.step_fast(sid, (prefix, _header(sid, k)), lane=lane))
            assert isinstance(r, StepResult) and r.session_id == sid and r.frame_index == k
            assert r.waypoints.shape == (5, 2) and r.batch_size >= 1 and r.total_ms > 0
            k += 1
        # the same message, joined: the ordinary SDK path
        r = loop.run_until_complete(c.step_raw(sid, prefix + _header(sid, k)))
        assert r.frame_index == k
        stale = [_typed(loop, lambda lane=lane: c.step_fast(sid, [prefix, _header(sid, 0)],
                                                      lane=lane)) for lane in lanes]
        stale.append(_typed(loop, lambda: c.step_raw(sid, prefix + _header(sid, 0))))
        want = ("FailedPrecondition", "FAILED_PRECONDITION", "frame_index",
                409 if transport == "rest" else None)
        assert stale == [want] * len(stale) and want[0] == FailedPrecondition.__name__
        missing = [_typed(loop, lambda lane=lane: c.step_fast("nope" * 8, prefix, lane=lane))
                   for lane in lanes]
        missing.append(_typed(loop, lambda: c.step_raw("nope" * 8, prefix)))
        assert len(set(missing)) == 1 and missing[0][:2] == (NotFound.__name__, "NOT_FOUND")
        loop.run_until_complete(c.close_session(sid))
    finally:
        loop.run_until_complete(c.close())
        loop.close()
        asyncio.set_event_loop(None)


def test_step_fast_lane_transport_errors():
    """A lane to a port nobody listens on is a TransportError (UNAVAILABLE); a server that
    accepts the connection and never answers is the client's DeadlineExceeded."""
    import asyncio

    from sim.client import AsyncClient, DeadlineExceeded, TransportError
    dead = socket.socket()
    dead.bind(("127.0.0.1", 0))
    dead_port = dead.getsockname()[1]
    dead.close()
    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(8)                       # the kernel accepts; nobody reads or answers
    prefix = _sensors()

    async def go():
        out = []
        for port in (dead_port, mute.getsockname()[1]):
            c = AsyncClient(f"http://127.0.0.1:{port}", "rest", timeout=0.5)
            try:
                await c.step_fast("s" * 32, (prefix, _header("s" * 32, 1)), lane=3)
            except (TransportError, DeadlineExceeded) as e:
                out.append((type(e), e.code, e.http_status))
            finally:
                await c.close()
        return out
    try:
        assert asyncio.run(go()) == [(TransportError, "UNAVAILABLE", None),
                                     (DeadlineExceeded, "DEADLINE_EXCEEDED", None)]
    finally:
        mute.close()


def test_step_fast_lane_survives_a_server_closing_it():
    """A server that answers one request per connection and then closes it (without saying
    so): the lane's next request, finding the connection closed (or gone before anything
    was read), goes out on a fresh one; every answer is the SDK's StepResult."""
    import asyncio

    from sim.client import AsyncClient
    answer = pb.StepResponse(session_id="s" * 32, frame_index=1, batch_size=2,
                             timings=pb.Timings(total_ms=1.5))
    answer.waypoints.add(x=0.5, y=-2.0)
    body = answer.SerializeToString()
    conns = []

    async def handle(r, w):
        conns.append(1)
        head = await r.readuntil(b"\r\n\r\n")
        n = int([ln for ln in head.decode().split("\r\n")
                 if ln.lower().startswith("content-length:")][0].split(":")[1])
        await r.readexactly(n)
        w.write(b"HTTP/1.1 200 OK\r\ncontent-type: application/x-protobuf\r\n"
                b"content-length: %d\r\n\r\n" % len(body) + body)
        await w.drain()
        w.close()

    async def go():
        srv = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = srv.sockets[0].getsockname()[1]
        async with AsyncClient(f"http://127.0.0.1:{port}", "rest", timeout=5.0) as c:
            out = []
            for k in range(3):
                await asyncio.sleep(0.05)        # the server's close reaches the client
                out.append(await c.step_fast("s" * 32, [b"", _header("s" * 32, k)], lane=0))
        srv.close()
        return out
    rs = asyncio.run(go())
    assert len(conns) == 3 and [r.batch_size for r in rs] == [2, 2, 2]
    assert rs[0].waypoints.tolist() == [[0.5, -2.0]] and rs[0].total_ms == 1.5


# ---------------------------------------------------------------------------- 2: CO test
def test_latency_includes_schedule_delay(slow_url):
    """A 300 ms server asked 10 times a second per vehicle: latency from the scheduled time
    grows with the backlog (far beyond 300 ms), while the naive send-to-answer time stays at
    ~300 ms; counts still add up."""
    rep = _load(slow_url, "grpc", [LoadStep(2, 10.0, 2.0)], drain_s=2.0)
    s = rep.steps[0]
    _adds_up(s)
    lat, rtt = s["latency_ms"], s["rtt_ms"]
    assert 290 <= rtt["p50"] <= 450, rtt                         # what closed loop would say
    assert lat["p99"] >= 2 * 300, lat                            # the honest figure
    assert lat["p50"] >= 1.5 * rtt["p50"], (lat, rtt)
    assert s["not_sent"].get("backlog", 0) > 0
    assert s["achieved_fps"] < 0.5 * s["offered_fps"]
    assert rep.knee == 0 and s["saturated"]
    assert s["goodput_frames"] == 0

    # skip mode: only the newest due frame is sent; staleness bounded by ~service + 2 periods
    rep = _load(slow_url, "grpc", [LoadStep(2, 10.0, 2.0)], drain_s=2.0, late="skip")
    s = rep.steps[0]
    _adds_up(s)
    assert s["not_sent"].get("skipped", 0) >= 10
    assert 300 <= s["latency_ms"]["p99"] < 800, s["latency_ms"]
    assert s["latency_ms"]["n"] > s["ok"]                       # skipped frames measured too


# ---------------------------------------------------------------------------- 3: knee
def _step(i, offered, achieved, p99, d=10.0):
    st = StepSamples(index=i, vehicles=int(offered // 10), rate_hz=10.0, duration_s=d)
    st.offered = int(offered * d)
    st.sent = st.offered
    st.ok = st.ok_in_window = int(achieved * d)
    st.errors["RESOURCE_EXHAUSTED"] = st.sent - st.ok
    n = st.ok
    hi = n - math.ceil(0.99 * n) + 1      # enough top values that p99 (nearest rank) == p99
    for j in range(n):
        st.latency_ms.append(p99 if j >= n - hi else p99 / 4)
        st.answer_t.append(j * d / max(1, n))
        st.lag_ms.append(0.5)
    st.good = sum(1 for v in st.latency_ms if v <= 100)
    return summarise(st, 100.0)


def test_knee_detection_on_synthetic_steps(tmp_path):
    steps = [_step(0, 40, 40, 20), _step(1, 80, 79, 30), _step(2, 160, 150, 60),
             _step(3, 320, 200, 900)]
    assert [s["latency_ms"]["p99"] for s in steps] == [20, 30, 60, 900]
    assert find_knee(steps) == 2                     # 150 < 95% of 160 (p99 still fine)
    assert not is_saturated(steps[2]) and is_saturated(steps[3])   # stop rule: 90%
    assert find_knee(steps[:2]) is None
    late = [_step(0, 40, 40, 20), _step(1, 80, 80, 130)]
    assert find_knee(late) == 1                      # p99 over the 100 ms deadline
    assert find_knee(late, deadline_ms=200) is None
    rep = LoadReport(config={"transport": "rest", "mode": "replay", "late": "queue",
                             "deadline_ms": 100.0, "url": "x"}, steps=steps)
    assert rep.knee == 2
    knee_row = [ln for ln in rep.table().splitlines() if "<knee" in ln]
    assert len(knee_row) == 1 and knee_row[0].lstrip().startswith("2")
    assert rep.max_sustained_fps() == 79
    paths = rep.write(tmp_path)
    assert json.loads(paths["json"].read_text())["knee_step"] == 2
    assert "knee at step 2" in paths["markdown"].read_text()
    assert paths["png"].stat().st_size > 1000


def test_ramp_and_url_parsing():
    assert [s.vehicles for s in parse_ramp("4..64", 10, 5)] == [4, 8, 16, 32, 64]
    assert [s.vehicles for s in parse_ramp("4..14:+4", 10, 5)] == [4, 8, 12, 14]
    assert [(s.vehicles, s.rate_hz) for s in parse_ramp("2x5,3", 10, 5)] == [(2, 5), (3, 10)]
    with pytest.raises(ValueError):
        parse_ramp("8..4", 10, 5)
    assert parse_url("http://h:8000") == ("rest", "http://h:8000")
    assert parse_url("h:50051") == ("grpc", "h:50051")
    assert parse_url("http://h:50051", "grpc") == ("grpc", "h:50051")
    assert parse_url("h:8000", "rest") == ("rest", "http://h:8000")


# ---------------------------------------------------------------------------- 4: CLI
_NO_TORCH = "import sys, runpy; sys.modules['torch'] = None; "


def _run(code: str):
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


@pytest.mark.parametrize("cmd", ["load", "drive"])
def test_cli_help_without_torch(cmd):
    r = _run(_NO_TORCH + f"sys.argv = ['vldrive-sim', '{cmd}', '--help']; "
             "runpy.run_module('sim.cli', run_name='__main__')")
    assert r.returncode == 0, r.stderr
    assert f"usage: vldrive-sim {cmd}" in r.stdout and "--url" in r.stdout


def test_package_imports_without_torch():
    r = _run(_NO_TORCH + "import sim, sim.load, sim.report, sim.cli; "
             "assert sys.modules['torch'] is None; print('ok')")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_cli_load_end_to_end(slow_url, tmp_path):
    """`vldrive-sim load` against the fake server: a ramp that stops at the saturated first
    step and writes its report."""
    from sim.cli import main
    rc = main(["load", "--url", slow_url, "--ramp", "1x2,4x10", "--duration", "1",
               "--drain-s", "1", "--frames", "2", "--frames-from", "synthetic",
               "--lidar-points", "100", "--no-progress", "--report", str(tmp_path)])
    assert rc == 0
    doc = json.loads((tmp_path / "load.json").read_text())
    assert doc["config"]["transport"] == "grpc" and doc["config"]["ramp"]
    # 1 vehicle at 2 Hz is served (300 ms < 500 ms), but p99 > 100 ms: saturated, stop
    assert len(doc["steps"]) == 1 and doc["knee_step"] == 0 and "saturated" in doc["stopped"]
    assert (tmp_path / "load.md").is_file() and (tmp_path / "load.png").is_file()
