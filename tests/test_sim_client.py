"""sim.client against real servers on the tiny preset: REST (uvicorn in a thread, real sockets)
and gRPC (in-process server) over one engine. Every transport gives the same drive; every
server error arrives as its typed exception; the SDK imports without torch."""
import asyncio
import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
import uvicorn

from service.grpc_server import build_server, set_serving
from service.rest import create_app
from sim.client import (JSON, PROTO, AsyncClient, Client, DeadlineExceeded, FailedPrecondition,
                        Frame, InvalidArgument, ModelInfo, NotFound, ResourceExhausted,
                        StepResult, TransportError, Unauthenticated, Unavailable, VLDriveError,
                        encode_step_json, encode_step_proto, patch_step_json, patch_step_proto)
from wire.v1 import policy_pb2 as pb

from service_helpers import arrays, make_engine

ROOT = Path(__file__).resolve().parents[1]
INSTR = "Turn left at the next intersection."
INSTR2 = "Go straight at the next intersection."
NOTICE = "Please watch out for the bicycle up ahead."
N = 5


def frame(t: int, speed: float = 3.0) -> Frame:
    cams, pts = arrays(t)
    return Frame(cameras=cams, lidar=pts, speed=speed, timestamp=t * 0.1)


FRAMES = [frame(t) for t in range(N)]


def extra(t: int) -> dict:
    """Text arriving with the frames: a notice with frame 2, a new instruction with frame 3."""
    return {2: {"notice": NOTICE}, 3: {"instruction": INSTR2}}.get(t, {})


@contextlib.contextmanager
def servers(**overrides):
    """One engine behind a uvicorn REST server (background thread) and a gRPC server."""
    eng = make_engine(**overrides)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    rest = uvicorn.Server(uvicorn.Config(create_app(eng), host="127.0.0.1", port=port,
                                         log_level="warning", lifespan="off"))
    th = threading.Thread(target=rest.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    gserver, gport, hs = build_server(eng, "127.0.0.1:0")
    gserver.start()
    set_serving(hs, True)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() - t0 < 10, "REST server did not become ready"
            time.sleep(0.02)
        yield SimpleNamespace(engine=eng, rest=url, grpc=f"127.0.0.1:{gport}")
    finally:
        rest.should_exit = True
        th.join(5)
        gserver.stop(0)
        eng.stop()
        sock.close()


@pytest.fixture(scope="module")
def stack():
    with servers() as s:
        yield s


@pytest.fixture(scope="module")
def strict():
    """API key k1 and room for one session."""
    with servers(api_key="k1", max_sessions=1) as s:
        yield s


KINDS = ["rest-proto", "rest-json", "grpc"]


def client_for(s, kind: str, cls=Client, **kw):
    if kind == "grpc":
        return cls(s.grpc, "grpc", **kw)
    return cls(s.rest, "rest", body=kind.split("-")[1], **kw)


def f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def assert_same(a: list[StepResult], b: list[StepResult]) -> None:
    """Equal model/controller outputs (JSON floats and protobuf float32 compared as float32)."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.waypoints.shape == y.waypoints.shape == (5, 2)
        assert np.allclose(f32(x.waypoints), f32(y.waypoints), atol=1e-6, rtol=0)
        assert np.allclose(f32([x.steer, x.throttle, x.end_probability]),
                           f32([y.steer, y.throttle, y.end_probability]), atol=1e-6, rtol=0)
        assert ((x.frame_index, x.brake, x.end_fired, x.kept_tokens, x.committed)
                == (y.frame_index, y.brake, y.end_fired, y.kept_tokens, y.committed))


def drive_sync(c: Client, stream: bool = False) -> list[StepResult]:
    sid = c.create_session(INSTR, vehicle_id="car-1").session_id
    if stream:
        with c.drive(sid) as d:
            out = [d.send(t, f, **extra(t)) for t, f in enumerate(FRAMES)]
    else:
        out = [c.step(sid, t, f, **extra(t)) for t, f in enumerate(FRAMES)]
    s = c.get_session(sid)
    assert (s.frames_seen, s.last_frame_index, s.instruction, s.vehicle_id) == (N, N - 1, INSTR2,
                                                                              "car-1")
    c.close_session(sid)
    with pytest.raises(NotFound):
        c.get_session(sid)
    assert all(r.session_id == sid for r in out)
    return out


async def drive_async(c: AsyncClient, stream: bool = False) -> list[StepResult]:
    async with c:
        sid = (await c.create_session(INSTR, vehicle_id="car-1")).session_id
        if stream:
            d = await c.drive(sid)
            async with d:
                out = [await d.send(t, f, **extra(t)) for t, f in enumerate(FRAMES)]
        else:
            out = [await c.step(sid, t, f, **extra(t)) for t, f in enumerate(FRAMES)]
        s = await c.get_session(sid)
        assert (s.frames_seen, s.instruction) == (N, INSTR2)
        await c.close_session(sid)
        with pytest.raises(NotFound):
            await c.get_session(sid)
        return out


def test_every_transport_gives_the_same_drive(stack):
    with client_for(stack, "rest-proto") as c:
        want = drive_sync(c)
    assert [r.frame_index for r in want] == list(range(N))
    r0 = want[0]
    assert isinstance(r0.waypoints, np.ndarray) and r0.waypoints.dtype == np.float64
    assert -1 <= r0.steer <= 1 and 0 <= r0.throttle <= 0.75 and r0.batch_size >= 1
    assert r0.total_ms >= r0.model_ms >= 0 and r0.queue_ms >= 0
    for kind in ("rest-json", "grpc"):
        with client_for(stack, kind) as c:
            assert_same(drive_sync(c), want)
    with client_for(stack, "grpc") as c:
        assert_same(drive_sync(c, stream=True), want)
    for kind in KINDS:
        assert_same(asyncio.run(drive_async(client_for(stack, kind, AsyncClient))), want)
    assert_same(asyncio.run(drive_async(client_for(stack, "grpc", AsyncClient), stream=True)),
                want)


def test_raw_images_and_preserialised_replay(stack):
    """image_format='raw' agrees across transports; replayed bodies (encoded once, re-targeted
    with patch_step_*) give what ordinary steps give."""
    with client_for(stack, "rest-json", image_format="raw") as a, \
            client_for(stack, "grpc", image_format="raw") as b:
        ra = [a.step(a.create_session(INSTR).session_id, 0, FRAMES[0])]
        rb = [b.step(b.create_session(INSTR).session_id, 0, FRAMES[0])]
        assert_same(ra, rb)

    with client_for(stack, "rest-proto") as c:
        sid = c.create_session(INSTR).session_id
        want = [c.step(sid, t, FRAMES[t]) for t in range(3)]
    protos = [encode_step_proto("", 0, f) for f in FRAMES[:3]]
    jsons = [encode_step_json(0, f) for f in FRAMES[:3]]
    with client_for(stack, "rest-proto") as c:
        sid = c.create_session(INSTR).session_id
        assert_same([c.step_raw(sid, patch_step_proto(b, frame_index=t), PROTO)
                     for t, b in enumerate(protos)], want)
        sid = c.create_session(INSTR).session_id
        assert_same([c.step_raw(sid, patch_step_json(b, t), JSON)
                     for t, b in enumerate(jsons)], want)
    with client_for(stack, "grpc") as c:
        sid = c.create_session(INSTR).session_id
        assert_same([c.step_msg(patch_step_proto(b, sid, t)) for t, b in enumerate(protos)],
                    want)
        sid = c.create_session(INSTR).session_id
        assert_same([c.step_raw(sid, patch_step_proto(b, frame_index=t))
                     for t, b in enumerate(protos)], want)
        sid = c.create_session(INSTR).session_id
        with c.drive(sid) as d:
            assert_same([d.send_msg(patch_step_proto(b, frame_index=t))
                         for t, b in enumerate(protos)], want)
    # patching really overrides, including back to 0 / empty
    m = pb.StepRequest.FromString(patch_step_proto(encode_step_proto("abc", 7, FRAMES[0]), "", 0))
    assert (m.session_id, m.frame_index) == ("", 0)
    assert pb.StepRequest.FromString(patch_step_proto(protos[0], frame_index=-3)).frame_index == -3


@pytest.mark.parametrize("kind", KINDS)
def test_typed_errors(stack, kind):
    rest = kind != "grpc"
    with client_for(stack, kind) as c:
        with pytest.raises(NotFound) as e:
            c.step("nope", 0, FRAMES[0])
        assert (e.value.code, e.value.message, e.value.field) == (
            "NOT_FOUND", "session_id: no session 'nope'", "session_id")
        assert e.value.http_status == (404 if rest else None)
        with pytest.raises(NotFound):
            c.get_session("nope")

        sid = c.create_session(INSTR).session_id
        c.step(sid, 1, FRAMES[0])
        with pytest.raises(FailedPrecondition) as e:
            c.step(sid, 0, FRAMES[1])                 # older, never applied (1 is answered again)
        assert e.value.field == "frame_index"
        assert e.value.message == "frame_index: 0 is not greater than the last frame index 1"
        assert e.value.http_status == (409 if rest else None)

        with pytest.raises(InvalidArgument) as e:
            c.step(sid, 2, frame(1, speed=-2.0))
        assert isinstance(e.value, VLDriveError) and e.value.code == "INVALID_ARGUMENT"
        assert e.value.field == "speed"
        assert e.value.message == "speed: must be >= 0, got -2.0"
        assert e.value.http_status == (422 if rest else None) and e.value.retry_after_s is None

        bad = Frame(cameras={k: v for k, v in FRAMES[1].cameras.items() if k != "rear"},
                    lidar=FRAMES[1].lidar, speed=3.0)
        with pytest.raises(InvalidArgument) as e:
            c.step(sid, 2, bad)
        assert e.value.field == "cameras.rear"
        with pytest.raises(InvalidArgument) as e:
            c.set_instruction(sid, "")
        assert e.value.field == "instruction"
        # rejected requests left the session as it was
        s = c.get_session(sid)
        assert (s.frames_seen, s.last_frame_index, s.instruction) == (1, 1, INSTR)
        s = c.add_notice(sid, NOTICE)
        assert s.notices == [NOTICE]
        assert c.set_instruction(sid, INSTR2).instruction == INSTR2
        c.close_session(sid)


def test_unauthenticated_and_resource_exhausted(strict):
    for kind in KINDS:
        rest = kind != "grpc"
        for key in (None, "wrong"):
            with client_for(strict, kind, api_key=key) as c:
                with pytest.raises(Unauthenticated) as e:
                    c.create_session(INSTR)
                assert e.value.message == "authorization: missing or wrong API key"
                assert e.value.http_status == (401 if rest else None)
        with client_for(strict, kind, api_key="k1") as c:
            sid = c.create_session(INSTR).session_id
            with pytest.raises(ResourceExhausted) as e:
                c.create_session(INSTR)
            assert e.value.retry_after_s == 1.0
            assert e.value.message == "sessions: limit of 1 live sessions reached"
            assert e.value.http_status == (429 if rest else None)
            assert c.step(sid, 0, FRAMES[0]).frame_index == 0
            c.close_session(sid)
    with client_for(strict, "grpc") as c:
        d = c.drive("whatever")
        with pytest.raises(Unauthenticated):
            d.send(0, FRAMES[0])
        d.close()

    async def run():
        async with client_for(strict, "grpc", AsyncClient, api_key="k1") as c:
            sid = (await c.create_session(INSTR)).session_id
            with pytest.raises(ResourceExhausted) as e:
                await c.create_session(INSTR)
            assert e.value.retry_after_s == 1.0
            await c.close_session(sid)
        async with client_for(strict, "rest-proto", AsyncClient) as c:
            with pytest.raises(Unauthenticated):
                await c.create_session(INSTR)
    asyncio.run(run())


def test_transport_error_for_a_closed_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with Client(f"http://127.0.0.1:{port}", timeout=5) as c:
        with pytest.raises(TransportError) as e:
            c.model_info()
        assert isinstance(e.value, Unavailable) and e.value.http_status is None
        assert not c.ready()
    with Client(f"127.0.0.1:{port}", "grpc", timeout=5) as c:
        with pytest.raises(TransportError):
            c.create_session(INSTR)
        with pytest.raises(TransportError):
            c.drive("x").send(0, FRAMES[0])

    async def run():
        for url, transport in ((f"http://127.0.0.1:{port}", "rest"), (f"127.0.0.1:{port}", "grpc")):
            async with AsyncClient(url, transport, timeout=5) as c:
                with pytest.raises(TransportError):
                    await c.model_info()
    asyncio.run(run())


def test_drive_stream_raises_for_a_bad_frame_and_goes_on(stack):
    with client_for(stack, "grpc") as c:
        sid = c.create_session(INSTR).session_id
        with c.drive(sid) as d:
            assert d.send(1, FRAMES[0]).frame_index == 1
            with pytest.raises(FailedPrecondition) as e:
                d.send(0, FRAMES[1])                  # older, never applied
            assert e.value.field == "frame_index"
            with pytest.raises(InvalidArgument) as e:
                d.send(2, Frame(FRAMES[1].cameras, b"x" * 13, 3.0))
            assert (e.value.field, e.value.message) == (
                "lidar", "lidar: 13 bytes is not a multiple of 16 (float32 x, y, z, intensity)")
            with pytest.raises(InvalidArgument) as e:
                d.send(2, frame(1, speed=-2.0))
            assert (e.value.field, e.value.message) == ("speed", "speed: must be >= 0, got -2.0")
            assert d.send(2, FRAMES[1]).frame_index == 2
        assert c.get_session(sid).frames_seen == 2
        # an unknown session ends the stream: the error sticks
        d = c.drive("missing")
        with pytest.raises(NotFound):
            d.send(0, FRAMES[0])
        with pytest.raises(NotFound):
            d.send(1, FRAMES[1])
        d.close()

    async def run():
        async with client_for(stack, "grpc", AsyncClient) as c:
            sid = (await c.create_session(INSTR)).session_id
            d = await c.drive(sid)
            assert (await d.send(0, FRAMES[0])).frame_index == 0
            with pytest.raises(InvalidArgument) as e:
                await d.send(1, frame(1, speed=-2.0))
            assert e.value.field == "speed"
            assert (await d.send(1, FRAMES[1])).frame_index == 1
            await d.close()
            d = await c.drive("missing")
            with pytest.raises(NotFound):
                await d.send(0, FRAMES[0])
            await d.close()
    asyncio.run(run())


def test_model_info_equal_over_both_transports(stack):
    with client_for(stack, "rest-json") as a, client_for(stack, "grpc") as b:
        ma, mb = a.model_info(), b.model_info()
        assert a.ready() and b.ready()
    assert isinstance(ma, ModelInfo) and ma == mb
    assert ma.preset == "vldrive-tiny" and ma.parameters > 0
    assert set(ma.sensor_spec["cameras"]) == {"front", "left", "right", "rear"}
    front = ma.sensor_spec["cameras"]["front"]
    assert FRAMES[0].cameras["front"].shape == (front["height"], front["width"], 3)
    assert ma.limits["max_sessions"] >= 1

    async def run():
        async with client_for(stack, "grpc", AsyncClient) as c:
            return await c.model_info()
    assert asyncio.run(run()) == ma


def test_one_client_shared_by_threads(stack):
    for kind in ("rest-proto", "grpc"):
        with client_for(stack, kind) as c:
            sids = [c.create_session(INSTR).session_id for _ in range(4)]
            out, errors = {}, []

            def vehicle(i):
                try:
                    out[i] = [c.step(sids[i], t, FRAMES[t]) for t in range(3)]
                except Exception as e:       # noqa: BLE001
                    errors.append(e)
            ths = [threading.Thread(target=vehicle, args=(i,)) for i in range(4)]
            for th in ths:
                th.start()
            for th in ths:
                th.join()
            assert not errors
            for i in range(4):
                assert [r.frame_index for r in out[i]] == [0, 1, 2]
                assert all(r.session_id == sids[i] for r in out[i])


def test_client_side_timeout_is_deadline_exceeded():
    """A server that never answers: the REST read and the gRPC call time out client-side."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    port = listener.getsockname()[1]
    try:
        with Client(f"http://127.0.0.1:{port}", timeout=0.3) as c:
            with pytest.raises(DeadlineExceeded) as e:
                c.model_info()
            assert e.value.http_status is None
        with Client(f"127.0.0.1:{port}", "grpc", timeout=0.3) as c:
            with pytest.raises(DeadlineExceeded):
                c.model_info()
            d = c.drive("x")                 # no per-message timeout in gRPC: the SDK's own
            with pytest.raises(DeadlineExceeded):
                d.send(0, FRAMES[0])
            with pytest.raises(DeadlineExceeded):   # the cancelled stream stays failed
                d.send(1, FRAMES[1])
            d.close()

        async def run():
            async with AsyncClient(f"127.0.0.1:{port}", "grpc", timeout=0.3) as c:
                with pytest.raises(DeadlineExceeded):
                    await c.model_info()
                d = await c.drive("x")
                with pytest.raises(DeadlineExceeded):
                    await d.send(0, FRAMES[0])
                await d.close()
        asyncio.run(run())
    finally:
        listener.close()


def test_sim_client_imports_without_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import sim.client as sdk\n"
            "assert 'torch' not in {m.split('.')[0] for m, v in sys.modules.items() if v}\n"
            "sdk.Client('http://127.0.0.1:9', timeout=1).close()\n"
            "sdk.Client('127.0.0.1:9', 'grpc', timeout=1).close()\n"
            "print('ok')")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"
