"""gRPC transport: unary and Drive give what REST gives; status codes; health; reflection;
sessions shared across transports; batched concurrent sessions equal sequential ones."""
import threading

import grpc
import pytest
from fastapi.testclient import TestClient
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.grpc_server import build_server, set_serving
from service.rest import create_app
from wire.v1 import policy_pb2 as pb
from wire.v1 import policy_pb2_grpc as pb_grpc

from service_helpers import json_step, make_engine, outcome_key, proto_step
from test_service_rest import INSTR, INSTR2, NOTICE, drive_json, f32, proto_to_dict


@pytest.fixture(scope="module")
def stack():
    eng = make_engine(max_batch=8, max_wait_ms=20.0)
    server, port, hs = build_server(eng, "127.0.0.1:0")
    server.start()
    set_serving(hs, True)
    chan = grpc.insecure_channel(f"127.0.0.1:{port}")
    yield eng, pb_grpc.PolicyStub(chan), TestClient(create_app(eng)), chan
    chan.close()
    server.stop(0)
    eng.stop()


def test_unary_and_stream_drive_equal_rest(stack):
    eng, stub, client, _ = stack
    _, rest = drive_json(client)
    want = [outcome_key(f32(o)) for o in rest]

    sid = stub.CreateSession(pb.CreateSessionRequest(instruction=INSTR.encode())).session_id
    unary = []
    for t in range(30):
        extra = {"instruction": INSTR2} if t == 10 else {}
        if t == 15:
            s = stub.AddNotice(pb.AddNoticeRequest(session_id=sid, notice=NOTICE.encode()))
            assert list(s.notices) == [NOTICE]
        unary.append(proto_to_dict(stub.Step(proto_step(t, session_id=sid, **extra))))
    assert [outcome_key(o) for o in unary] == want

    # Drive: the notice arrives in-band with frame 15 (applied before that frame, like above)
    sid2 = stub.CreateSession(pb.CreateSessionRequest(instruction=INSTR.encode())).session_id

    def frames():
        for t in range(30):
            extra = {}
            if t == 10:
                extra["instruction"] = INSTR2
            if t == 15:
                extra["notice"] = NOTICE
            yield proto_step(t, session_id=sid2 if t == 0 else "", **extra)
    streamed = [proto_to_dict(r) for r in stub.Drive(frames())]
    assert [outcome_key(o) for o in streamed] == want
    s = stub.GetSession(pb.SessionRef(session_id=sid2))
    assert s.frames_seen == 30 and s.instruction == INSTR2


def test_session_opened_over_rest_steps_over_grpc(stack):
    eng, stub, client, _ = stack
    sid = client.post("/v1/sessions", json={"instruction": INSTR}).json()["session_id"]
    r = stub.Step(proto_step(0, session_id=sid))
    assert r.frame_index == 0 and len(r.waypoints) == 5
    assert client.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 1
    assert stub.CloseSession(pb.SessionRef(session_id=sid)).closed
    assert client.get(f"/v1/sessions/{sid}").status_code == 404


def test_grpc_status_codes(stack):
    eng, stub, client, _ = stack
    with pytest.raises(grpc.RpcError) as e:
        stub.Step(proto_step(0, session_id="nope"))
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    assert e.value.details() == "session_id: no session 'nope'"
    sid = stub.CreateSession(pb.CreateSessionRequest(instruction=INSTR.encode())).session_id
    stub.Step(proto_step(3, session_id=sid))
    with pytest.raises(grpc.RpcError) as e:
        stub.Step(proto_step(2, session_id=sid))           # older than the last, never applied
    assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    bad = proto_step(4, session_id=sid)
    del bad.cameras["rear"]
    with pytest.raises(grpc.RpcError) as e:
        stub.Step(bad)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details() == "cameras.rear: missing camera view (expected front, left, right, rear)"
    with pytest.raises(grpc.RpcError) as e:
        stub.SetInstruction(pb.SetInstructionRequest(session_id=sid, instruction=b"\xff"))
    assert (e.value.code(), e.value.details()) == (grpc.StatusCode.INVALID_ARGUMENT,
                                                   "instruction: not valid UTF-8")
    with pytest.raises(grpc.RpcError) as e:
        stub.Step(proto_step(4, session_id=sid, speed=-2.0))
    assert e.value.details() == "speed: must be >= 0, got -2.0"
    with pytest.raises(grpc.RpcError) as e:
        stub.Step(proto_step(4, session_id=sid, speed=1e30))     # finite in float32
    assert (e.value.code(), e.value.details()) == (grpc.StatusCode.INVALID_ARGUMENT,
                                                   "speed: must be <= 100 m/s, got 1.0000000150474662e+30")
    s = stub.GetSession(pb.SessionRef(session_id=sid))
    assert s.frames_seen == 1 and s.last_frame_index == 3 and s.instruction == INSTR


def test_drive_stream_reports_bad_frames_in_band_and_goes_on(stack):
    eng, stub, client, _ = stack
    sid = stub.CreateSession(pb.CreateSessionRequest(instruction=INSTR.encode())).session_id

    def frames():
        yield proto_step(0, session_id=sid)
        yield proto_step(0)                           # repeated index: answered again
        bad = proto_step(1)
        bad.lidar = b"x" * 13
        yield bad
        yield proto_step(1)
    out = list(stub.Drive(frames()))
    assert [o.error.code for o in out] == ["", "", "INVALID_ARGUMENT", ""]
    assert out[1] == out[0]                           # the same answer, not a second step
    assert out[2].error.message == "lidar: 13 bytes is not a multiple of 16 (float32 x, y, z, intensity)"
    assert out[2].error.field == "lidar"
    assert [o.frame_index for o in out] == [0, 0, 1, 1]
    assert stub.GetSession(pb.SessionRef(session_id=sid)).frames_seen == 2
    with pytest.raises(grpc.RpcError) as e:
        list(stub.Drive(iter([proto_step(0, session_id="missing")])))
    assert e.value.code() == grpc.StatusCode.NOT_FOUND


def test_api_key_over_grpc():
    eng = make_engine(api_key="k1")
    server, port, hs = build_server(eng, "127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            stub = pb_grpc.PolicyStub(ch)
            with pytest.raises(grpc.RpcError) as e:
                stub.CreateSession(pb.CreateSessionRequest())
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            sid = stub.CreateSession(pb.CreateSessionRequest(),
                                     metadata=(("authorization", "Bearer k1"),)).session_id
            r = stub.GetSession(pb.SessionRef(session_id=sid), metadata=(("x-api-key", "k1"),))
            assert r.session_id == sid
            # health needs no key
            h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""))
            assert h.status == health_pb2.HealthCheckResponse.NOT_SERVING
    finally:
        server.stop(0)
        eng.stop()


def test_health_and_reflection(stack):
    *_, chan = stack
    h = health_pb2_grpc.HealthStub(chan).Check(
        health_pb2.HealthCheckRequest(service="vldrive.v1.Policy"))
    assert h.status == health_pb2.HealthCheckResponse.SERVING
    refl = reflection_pb2_grpc.ServerReflectionStub(chan)
    resp = next(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert {"vldrive.v1.Policy", "grpc.health.v1.Health"} <= names


def test_eight_concurrent_sessions_equal_sequential(stack):
    eng, stub, client, _ = stack
    T = 6
    instrs = [INSTR, INSTR2, "Follow the road.", "Switch to left lane."] * 2
    seq = []
    for i in range(8):
        sid = stub.CreateSession(pb.CreateSessionRequest(instruction=instrs[i].encode())).session_id
        seq.append([outcome_key(proto_to_dict(stub.Step(proto_step(t + i, session_id=sid))))
                    for t in range(T)])
    sids = [stub.CreateSession(pb.CreateSessionRequest(instruction=instrs[i].encode())).session_id
            for i in range(8)]
    conc = [[None] * T for _ in range(8)]
    batch_sizes = []
    barrier = threading.Barrier(8)

    def vehicle(i):
        for t in range(T):
            barrier.wait()
            r = stub.Step(proto_step(t + i, session_id=sids[i]))
            batch_sizes.append(r.batch_size)
            conc[i][t] = outcome_key(proto_to_dict(r))
    ths = [threading.Thread(target=vehicle, args=(i,)) for i in range(8)]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    assert max(batch_sizes) > 1, "steps should have been batched"
    for i in range(8):
        for t in range(T):
            a, b = seq[i][t], conc[i][t]
            assert a[0] == b[0] and a[7] == b[7] and a[4] == b[4]
            assert max(abs(x - y) for p, q in zip(a[1], b[1]) for x, y in zip(p, q)) <= 1e-5
            assert abs(a[2] - b[2]) <= 1e-4 and abs(a[5] - b[5]) <= 1e-5


def test_errors_carry_code_field_and_retry_as_rich_details():
    """google.rpc.Status details (grpcio-status): ErrorInfo (our code), BadRequest (the field),
    RetryInfo; the same fields a REST error body and a Drive in-band error carry."""
    from google.rpc import error_details_pb2
    from grpc_status import rpc_status

    eng = make_engine(max_sessions=1)
    server, port, _ = build_server(eng, "127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            stub = pb_grpc.PolicyStub(ch)
            sid = stub.CreateSession(pb.CreateSessionRequest()).session_id
            with pytest.raises(grpc.RpcError) as e:
                stub.Step(proto_step(0, session_id=sid, speed=-2.0))
            st = rpc_status.from_call(e.value)
            info, bad = error_details_pb2.ErrorInfo(), error_details_pb2.BadRequest()
            assert st.details[0].Unpack(info) and st.details[1].Unpack(bad)
            assert (info.reason, info.domain) == ("INVALID_ARGUMENT", "vldrive.v1")
            assert bad.field_violations[0].field == "speed"
            assert bad.field_violations[0].description == "speed: must be >= 0, got -2.0"
            with pytest.raises(grpc.RpcError) as e:
                stub.CreateSession(pb.CreateSessionRequest())
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            st = rpc_status.from_call(e.value)
            retry = error_details_pb2.RetryInfo()
            assert any(d.Unpack(retry) for d in st.details if d.Is(retry.DESCRIPTOR))
            assert retry.retry_delay.seconds == 1
            assert dict(e.value.trailing_metadata())["retry-after"] == "1"
            out = list(stub.Drive(iter([proto_step(0, session_id=sid, speed=-2.0)])))
            err = out[0].error
            assert (err.code, err.field, err.message) == (
                "INVALID_ARGUMENT", "speed", "speed: must be >= 0, got -2.0")
            assert not err.HasField("retry_after_s")
    finally:
        server.stop(0)
        eng.stop()
