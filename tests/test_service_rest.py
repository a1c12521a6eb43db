"""REST transport over the engine: a drive, both body formats, every error, limits, drain."""
import base64
import json
import math
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.rest import PROTO, create_app
from wire.v1 import policy_pb2 as pb

from service_helpers import json_step, make_engine, outcome_key, proto_step

INSTR = "Turn left at the next intersection."
INSTR2 = "Go straight at the next intersection."
NOTICE = "Please watch out for the bicycle up ahead."


@pytest.fixture(scope="module")
def engine():
    eng = make_engine()
    yield eng
    eng.stop()


@pytest.fixture(scope="module")
def client(engine):
    return TestClient(create_app(engine))


def open_session(client, **body):
    r = client.post("/v1/sessions", json={"instruction": INSTR, **body})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def drive_json(client, n=30):
    sid = open_session(client)
    outs = []
    for t in range(n):
        extra = {}
        if t == 10:
            extra["instruction"] = INSTR2
        if t == 15:
            r = client.post(f"/v1/sessions/{sid}/notice", json={"notice": NOTICE})
            assert r.status_code == 200 and r.json()["notices"] == [NOTICE]
        r = client.post(f"/v1/sessions/{sid}/steps", json=json_step(t, **extra))
        assert r.status_code == 200, r.text
        outs.append(r.json())
    return sid, outs


def drive_proto(client, n=30):
    r = client.post("/v1/sessions", content=pb.CreateSessionRequest(
        instruction=INSTR.encode()).SerializeToString(), headers={"content-type": PROTO})
    assert r.status_code == 201 and r.headers["content-type"] == PROTO
    sid = pb.Session.FromString(r.content).session_id
    outs = []
    for t in range(n):
        extra = {"instruction": INSTR2} if t == 10 else {}
        if t == 15:
            r = client.post(f"/v1/sessions/{sid}/notice", headers={"content-type": PROTO},
                            content=pb.AddNoticeRequest(notice=NOTICE.encode()).SerializeToString())
            assert r.status_code == 200 and list(pb.Session.FromString(r.content).notices) == [NOTICE]
        r = client.post(f"/v1/sessions/{sid}/steps", headers={"content-type": PROTO},
                        content=proto_step(t, **extra).SerializeToString())
        assert r.status_code == 200, r.text
        outs.append(proto_to_dict(pb.StepResponse.FromString(r.content)))
    return sid, outs


def proto_to_dict(m) -> dict:
    return {"frame_index": m.frame_index, "waypoints": [{"x": w.x, "y": w.y} for w in m.waypoints],
            "steer": m.steer, "throttle": m.throttle, "brake": m.brake,
            "end_probability": m.end_probability, "end_fired": m.end_fired,
            "kept_tokens": m.kept_tokens, "committed": m.committed}


def f32(d: dict) -> dict:
    """Round floats through float32 as protobuf does, so JSON and protobuf answers compare."""
    out = dict(d)
    for k in ("steer", "throttle", "end_probability"):
        out[k] = float(np.float32(d[k]))
    out["waypoints"] = [{"x": float(np.float32(w["x"])), "y": float(np.float32(w["y"]))}
                        for w in d["waypoints"]]
    return out


def test_drive_json_and_protobuf_identical(client):
    sid, outs = drive_json(client)
    assert [o["frame_index"] for o in outs] == list(range(30))
    for o in outs:
        assert len(o["waypoints"]) == 5
        assert -1 <= o["steer"] <= 1 and 0 <= o["throttle"] <= 0.75
        assert isinstance(o["brake"], bool) and 0 <= o["end_probability"] <= 1
        assert o["kept_tokens"] >= 3
        assert set(o["timings"]) == {"queue_ms", "model_ms", "total_ms"}
        assert o["timings"]["total_ms"] >= o["timings"]["model_ms"]
    assert [o["committed"] for o in outs[:4]] == [True, False, True, False]
    s = client.get(f"/v1/sessions/{sid}").json()
    assert s["frames_seen"] == 30 and s["last_frame_index"] == 29
    assert s["instruction"] == INSTR2
    _, pouts = drive_proto(client)
    assert [outcome_key(f32(o)) for o in outs] == [outcome_key(o) for o in pouts]


def test_png_bodies_equal_raw_bodies(client):
    a, b = open_session(client), open_session(client)
    for t in range(3):
        ra = client.post(f"/v1/sessions/{a}/steps", json=json_step(t)).json()
        rb = client.post(f"/v1/sessions/{b}/steps", json=json_step(t, png=True)).json()
        assert outcome_key(ra) == outcome_key(rb)


def test_session_lifecycle_and_summary(client):
    r = client.post("/v1/sessions", json={"vehicle_id": "ego-7", "instruction": INSTR,
                                          "options": {"frame_window": 8, "lm_frame_stride": 1}})
    s = r.json()
    assert r.status_code == 201 and s["vehicle_id"] == "ego-7"
    assert s["options"] == {"frame_window": 8, "lm_frame_stride": 1}
    assert len(s["session_id"]) >= 22 and s["frames_seen"] == 0 and s["last_frame_index"] == -1
    sid = s["session_id"]
    for t in range(10):
        client.post(f"/v1/sessions/{sid}/steps", json=json_step(t))
    s = client.get(f"/v1/sessions/{sid}").json()
    assert s["cached_frames"] == 7                       # window 8 → 7 cached frames
    assert s["memory_bytes"] > 0 and s["cached_tokens"] > 7
    r = client.post(f"/v1/sessions/{sid}/instruction", json={"instruction": INSTR2})
    assert r.status_code == 200 and r.json()["cached_frames"] == 0
    assert r.json()["instruction"] == INSTR2 and r.json()["frames_seen"] == 10
    assert client.delete(f"/v1/sessions/{sid}").json() == {"session_id": sid, "closed": True}
    assert client.get(f"/v1/sessions/{sid}").status_code == 404


def test_session_without_instruction(client):
    r = client.post("/v1/sessions", json={})
    assert r.status_code == 201 and r.json()["instruction"] == ""
    sid = r.json()["session_id"]
    assert client.post(f"/v1/sessions/{sid}/steps", json=json_step(0)).status_code == 200


# ---------------------------------------------------------------- errors leave state untouched

def _err(r, status, code, message):
    assert r.status_code == status, r.text
    e = r.json()["error"]
    assert e["code"] == code, e
    assert e["message"] == message if isinstance(message, str) else message(e["message"]), e
    return e


def _bad_frames():
    """(name, body mutator, expected message)."""
    def drop(view):
        def f(b):
            del b["cameras"][view]
        return f

    def extra(b):
        b["cameras"]["top"] = b["cameras"]["front"]

    def raw_of(view, arr):
        def f(b):
            b["cameras"][view] = {"raw": {"data": base64.b64encode(arr.tobytes()).decode(),
                                          "height": arr.shape[0], "width": arr.shape[1],
                                          "channels": arr.shape[2] if arr.ndim == 3 else 1}}
        return f

    def setk(k, v):
        def f(b):
            b[k] = v
        return f

    def undecodable(b):
        b["cameras"]["left"] = {"encoded": base64.b64encode(b"\x89PNG not really").decode()}

    nan_lidar = np.zeros((5, 4), np.float32)
    nan_lidar[3, 2] = np.nan
    huge_lidar = np.zeros((5, 4), np.float32)
    huge_lidar[2, 3] = 3e38
    return [
        ("missing camera", drop("rear"),
         "cameras.rear: missing camera view (expected front, left, right, rear)"),
        ("extra camera", extra,
         "cameras.top: unexpected camera view (expected front, left, right, rear)"),
        ("wrong size", raw_of("left", np.zeros((80, 120, 3), np.uint8)),
         "cameras.left: expected 100x75 (width x height), got 120x80"),
        ("wrong channels", raw_of("right", np.zeros((75, 100, 1), np.uint8)),
         "cameras.right: expected 3 channels (RGB), got 1"),
        ("undecodable", undecodable, "cameras.left: cannot decode image (expected JPEG or PNG)"),
        ("lidar length", setk("lidar", base64.b64encode(b"x" * 13).decode()),
         "lidar: 13 bytes is not a multiple of 16 (float32 x, y, z, intensity)"),
        ("lidar nan", setk("lidar", base64.b64encode(nan_lidar.tobytes()).decode()),
         "lidar: non-finite value in point 3"),
        ("speed nan", setk("speed", math.nan), "speed: must be finite, got nan"),
        ("speed inf", setk("speed", math.inf), "speed: must be finite, got inf"),
        ("negative speed", setk("speed", -1.0), "speed: must be >= 0, got -1.0"),
        # finite but absurd: once overflowed float32 inside the model and poisoned the session.
        # speed is the proto's float32, so 1e30 arrives as the float32 nearest to it (as over
        # gRPC), and 1e39 does not fit one at all (the JSON mapping refuses it)
        ("speed 1e30", setk("speed", 1e30),
         "speed: must be <= 100 m/s, got 1.0000000150474662e+30"),
        ("speed 1e39", setk("speed", 1e39),
         "speed: 1e+39 is out of range for float32 (|value| <= 3.4e38)"),
        ("lidar 3e38", setk("lidar", base64.b64encode(huge_lidar.tobytes()).decode()),
         "lidar: value out of range in point 2 (|x|, |y|, |z|, |intensity| must be <= 1000)"),
        ("empty instruction", setk("instruction", "   "), "instruction: must not be empty"),
        ("frame_index bool", setk("frame_index", True),
         "frame_index: Input should be a valid integer"),
        ("frame_index string", setk("frame_index", "3"),
         "frame_index: Input should be a valid integer"),
        ("frame_index 2^63", setk("frame_index", 2 ** 63),
         "frame_index: Input should be less than or equal to 9223372036854775807"),
        # text travels as the message's UTF-8 bytes (as over protobuf): the size is in bytes
        ("huge instruction", setk("instruction", "a" * 100_000),
         "instruction: too long (100000 bytes; 128 tokens are at most 2688 characters)"),
        ("long instruction", setk("instruction", "turn left " * 200),
         lambda m: m.startswith("instruction: too long (")),
        ("non-utf8 notice", setk("notice", "bad \udc80 text"), "notice: not valid UTF-8"),
        ("bad base64", setk("lidar", "%%%"), "lidar: not valid base64"),
    ]


@pytest.mark.parametrize("name,mutate,message", _bad_frames(), ids=[x[0] for x in _bad_frames()])
def test_bad_frames_422_naming_field_state_untouched(client, name, mutate, message):
    sid = open_session(client)
    ctl = open_session(client)
    for t in range(3):
        client.post(f"/v1/sessions/{sid}/steps", json=json_step(t))
        client.post(f"/v1/sessions/{ctl}/steps", json=json_step(t))
    before = client.get(f"/v1/sessions/{sid}").json()
    body = json_step(3)
    mutate(body)
    # JSON allows NaN/Infinity literals only through a non-strict encoder
    r = client.post(f"/v1/sessions/{sid}/steps", content=json.dumps(body),
                    headers={"content-type": "application/json"})
    _err(r, 422, "INVALID_ARGUMENT", message)
    after = client.get(f"/v1/sessions/{sid}").json()
    assert {k: v for k, v in after.items() if k not in ("age_s", "idle_s")} == \
        {k: v for k, v in before.items() if k not in ("age_s", "idle_s")}
    # the next good frame gives what a session that never saw the bad one gives
    a = client.post(f"/v1/sessions/{sid}/steps", json=json_step(3)).json()
    b = client.post(f"/v1/sessions/{ctl}/steps", json=json_step(3)).json()
    assert outcome_key(a) == outcome_key(b)


@pytest.mark.parametrize("raw,message", [
    (b"[" * 100_000, "body: not valid JSON: nested too deeply"),
    (b'{"frame_index": ' + b"9" * 5000 + b"}", "body: not valid JSON: Exceeds the limit"),
])
def test_hostile_json_bodies_422(client, raw, message):
    sid = open_session(client)
    r = client.post(f"/v1/sessions/{sid}/steps", content=raw,
                    headers={"content-type": "application/json"})
    _err(r, 422, "INVALID_ARGUMENT", lambda m: m.startswith(message))
    assert client.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 0


def test_non_utf8_over_protobuf_names_field(client):
    sid = open_session(client)
    msg = pb.SetInstructionRequest(instruction=b"\xff\xfe turn")
    r = client.post(f"/v1/sessions/{sid}/instruction", content=msg.SerializeToString(),
                    headers={"content-type": PROTO})
    _err(r, 422, "INVALID_ARGUMENT", "instruction: not valid UTF-8")
    assert client.get(f"/v1/sessions/{sid}").json()["instruction"] == INSTR


def test_unknown_session_404(client):
    r = client.post("/v1/sessions/nope/steps", json=json_step(0))
    _err(r, 404, "NOT_FOUND", "session_id: no session 'nope'")
    _err(client.get("/v1/sessions/nope"), 404, "NOT_FOUND", "session_id: no session 'nope'")
    _err(client.delete("/v1/sessions/nope"), 404, "NOT_FOUND", "session_id: no session 'nope'")


def test_frame_index_must_increase_409(client):
    sid = open_session(client)
    first = client.post(f"/v1/sessions/{sid}/steps", json=json_step(5)).json()
    # a retry of the frame index just applied is answered again (idempotent), not re-run
    again = client.post(f"/v1/sessions/{sid}/steps", json=json_step(5))
    assert again.status_code == 200 and again.json() == first
    for t in (4, 0):                     # never applied: older than the last frame
        r = client.post(f"/v1/sessions/{sid}/steps", json=json_step(t))
        _err(r, 409, "FAILED_PRECONDITION",
             f"frame_index: {t} is not greater than the last frame index 5")
    assert client.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 1
    assert client.post(f"/v1/sessions/{sid}/steps", json=json_step(6)).status_code == 200


def test_concurrent_step_on_one_session_409_aborted():
    eng = make_engine(max_wait_ms=400.0, max_batch=8)     # the worker waits to fill a batch
    try:
        c = TestClient(create_app(eng))
        sid = open_session(c)
        open_session(c)                 # an idle second vehicle: the worker waits to batch
        first = {}
        th = threading.Thread(target=lambda: first.setdefault(
            "r", c.post(f"/v1/sessions/{sid}/steps", json=json_step(0))))
        th.start()
        deadline = time.time() + 5
        while not eng.store.get(sid, None).busy and time.time() < deadline:
            time.sleep(0.005)
        r = c.post(f"/v1/sessions/{sid}/steps", json=json_step(1))
        _err(r, 409, "ABORTED", "session_id: another request for this session is in flight")
        th.join()
        assert first["r"].status_code == 200
        s = c.get(f"/v1/sessions/{sid}").json()
        assert s["frames_seen"] == 1 and s["last_frame_index"] == 0
    finally:
        eng.stop()


def test_one_key_per_client_each_owns_its_sessions():
    eng = make_engine(api_key="alpha, beta")
    try:
        c = TestClient(create_app(eng))
        a, b = {"authorization": "Bearer alpha"}, {"x-api-key": "beta"}
        sid = c.post("/v1/sessions", json={"instruction": INSTR}, headers=a).json()["session_id"]
        assert c.get(f"/v1/sessions/{sid}", headers=a).status_code == 200
        _err(c.get(f"/v1/sessions/{sid}", headers=b), 404, "NOT_FOUND",
             f"session_id: no session {sid!r}")
        _err(c.post(f"/v1/sessions/{sid}/steps", json=json_step(0), headers=b), 404,
             "NOT_FOUND", f"session_id: no session {sid!r}")
        for bad in ("alpha, beta", "", "gamma", "alph"):
            _err(c.get(f"/v1/sessions/{sid}", headers={"x-api-key": bad}), 401,
                 "UNAUTHENTICATED", "authorization: missing or wrong API key")
    finally:
        eng.stop()


def test_api_key_and_ownership():
    eng = make_engine(api_key="s3cret")
    try:
        c = TestClient(create_app(eng))
        _err(c.post("/v1/sessions", json={}), 401, "UNAUTHENTICATED",
             "authorization: missing or wrong API key")
        _err(c.post("/v1/sessions", json={}, headers={"authorization": "Bearer nope"}), 401,
             "UNAUTHENTICATED", "authorization: missing or wrong API key")
        assert c.get("/livez").status_code == 200 and c.get("/readyz").status_code == 200
        # a non-ASCII key is a wrong key, not a 500; X-API-Key works as over gRPC
        _err(c.post("/v1/sessions", json={}, headers={"authorization": "Bearer s3crét".encode()}),
             401, "UNAUTHENTICATED", "authorization: missing or wrong API key")
        assert c.post("/v1/sessions", json={}, headers={"x-api-key": "s3cret"}).status_code == 201
        ok = {"authorization": "Bearer s3cret"}
        r = c.post("/v1/sessions", json={"instruction": INSTR}, headers=ok)
        assert r.status_code == 201
        sid = r.json()["session_id"]
        assert c.post(f"/v1/sessions/{sid}/steps", json=json_step(0), headers=ok).status_code == 200
        # another key's view: the session does not exist
        eng.settings.api_key = "other"
        other = {"authorization": "Bearer other"}
        _err(c.get(f"/v1/sessions/{sid}", headers=other), 404, "NOT_FOUND",
             f"session_id: no session {sid!r}")
        _err(c.post(f"/v1/sessions/{sid}/steps", json=json_step(1), headers=other), 404,
             "NOT_FOUND", f"session_id: no session {sid!r}")
        eng.settings.api_key = "s3cret"
        assert c.get(f"/v1/sessions/{sid}", headers=ok).json()["frames_seen"] == 1
    finally:
        eng.stop()


def test_limits_sessions_body_options():
    eng = make_engine(max_sessions=2, max_body_bytes=200_000)
    try:
        c = TestClient(create_app(eng))
        open_session(c)
        sid = open_session(c)
        r = c.post("/v1/sessions", json={})
        _err(r, 429, "RESOURCE_EXHAUSTED", "sessions: limit of 2 live sessions reached")
        assert r.headers["retry-after"] == "1"
        big = json_step(0)
        big["lidar"] = base64.b64encode(np.zeros((20000, 4), np.float32).tobytes()).decode()
        r = c.post(f"/v1/sessions/{sid}/steps", json=big)
        _err(r, 413, "PAYLOAD_TOO_LARGE", lambda m: m.startswith("body: ") and "exceed" in m)
        assert c.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 0
        c.delete(f"/v1/sessions/{sid}")
        r = c.post("/v1/sessions", json={"options": {"frame_window": 41}})
        _err(r, 422, "INVALID_ARGUMENT", "options.frame_window: must be between 1 and 40, got 41")
        r = c.post("/v1/sessions", json={"options": {"lm_frame_stride": 9}})
        _err(r, 422, "INVALID_ARGUMENT",
             "options.lm_frame_stride: must be between 1 and 8, got 9")
        r = c.post("/v1/sessions", json={"instruction": 5})
        _err(r, 422, "INVALID_ARGUMENT", lambda m: m.startswith("instruction: "))
        r = c.post("/v1/sessions", json={"instrucion": "x"})
        _err(r, 422, "INVALID_ARGUMENT", lambda m: m.startswith("instrucion: "))
        assert len(eng.store) == 1
    finally:
        eng.stop()


def test_ttl_expiry():
    now = [1000.0]
    eng = make_engine(session_ttl_s=30.0, clock=lambda: now[0])
    try:
        c = TestClient(create_app(eng))
        sid = open_session(c)
        now[0] += 29
        assert c.get(f"/v1/sessions/{sid}").status_code == 200
        assert c.post(f"/v1/sessions/{sid}/steps", json=json_step(0)).status_code == 200
        now[0] += 31
        _err(c.get(f"/v1/sessions/{sid}"), 404, "NOT_FOUND", f"session_id: no session {sid!r}")
        assert len(eng.store) == 0
        assert "vldrive_session_evictions_total 1.0" in c.get("/metrics").text
    finally:
        eng.stop()


def test_full_queue_429():
    eng = make_engine(queue_size=1, max_wait_ms=0.0, max_batch=1)
    try:
        c = TestClient(create_app(eng))
        sids = [open_session(c) for _ in range(3)]
        encode = eng.model.encode

        def slow_encode(x):                  # keep the worker busy so the queue fills up
            time.sleep(0.5)
            return encode(x)
        eng.model.encode = slow_encode
        results = {}

        def go(i):
            results[i] = c.post(f"/v1/sessions/{sids[i]}/steps", json=json_step(0))
        threads = [threading.Thread(target=go, args=(i,)) for i in range(3)]
        for th in threads:
            th.start()
            time.sleep(0.05)
        for th in threads:
            th.join()
        codes = sorted(r.status_code for r in results.values())
        assert codes.count(429) >= 1 and codes.count(200) >= 1, codes
        r429 = next(r for r in results.values() if r.status_code == 429)
        _err(r429, 429, "RESOURCE_EXHAUSTED", "queue: full (1 pending steps)")
        assert "retry-after" in r429.headers
        for i, r in results.items():            # a refused step left its session untouched
            fs = c.get(f"/v1/sessions/{sids[i]}").json()["frames_seen"]
            assert fs == (1 if r.status_code == 200 else 0)
        text = c.get("/metrics").text                # each refusal counted once
        assert f'vldrive_rejections_total{{reason="queue_full"}} {codes.count(429)}.0' in text
        assert "resource_exhausted" not in text
    finally:
        eng.stop()


def test_lone_session_does_not_wait_for_a_batch():
    eng = make_engine(max_wait_ms=2000.0, max_batch=8)
    try:
        c = TestClient(create_app(eng))
        sid = open_session(c)
        r = c.post(f"/v1/sessions/{sid}/steps", json=json_step(0)).json()
        assert r["timings"]["queue_ms"] < 1000          # not the 2 s batch-fill wait
    finally:
        eng.stop()


def _step_in_flight(c, eng, sid):
    """Post a step for ``sid`` from a thread and return once the engine has it in flight:
    (the thread, a dict that gets the response as "r")."""
    res = {}
    th = threading.Thread(target=lambda: res.setdefault(
        "r", c.post(f"/v1/sessions/{sid}/steps", json=json_step(0))))
    th.start()
    while not eng.store.get(sid, None).busy:
        time.sleep(0.005)
    return th, res


def test_deadline_exceeded_drops_step():
    # the one worker is busy with another vehicle's (slowed) step, so this step cannot start
    # within its 50 ms; no batch-fill wait (max_wait_ms=0) lets it join that batch
    eng = make_engine(max_wait_ms=0.0, max_batch=8)
    try:
        c = TestClient(create_app(eng))
        sid = open_session(c)
        other = open_session(c)
        encode = eng.model.encode
        started = threading.Event()

        def slow_encode(*a, **k):
            started.set()
            time.sleep(0.5)
            return encode(*a, **k)
        eng.model.encode = slow_encode                # an instance attribute, removed below
        th, res = _step_in_flight(c, eng, other)
        # "busy" is set when the step is queued; wait until the worker has taken that batch,
        # else this step can still join it (the flake CI saw: batch_size 2, 200)
        assert started.wait(10.0)
        r = c.post(f"/v1/sessions/{sid}/steps", json=json_step(0, deadline_ms=50))
        th.join()
        del eng.model.encode
        assert res["r"].status_code == 200
        _err(r, 504, "DEADLINE_EXCEEDED",
             lambda m: m.startswith("deadline_ms: step could not start before its deadline"))
        s = c.get(f"/v1/sessions/{sid}").json()
        assert s["frames_seen"] == 0 and s["last_frame_index"] == -1
        assert c.post(f"/v1/sessions/{sid}/steps", json=json_step(0)).status_code == 200
        assert 'vldrive_rejections_total{reason="deadline"} 1.0' in c.get("/metrics").text
    finally:
        eng.stop()


def test_drain_refuses_new_sessions_and_finishes_inflight():
    eng = make_engine(max_wait_ms=300.0, max_batch=8)
    try:
        c = TestClient(create_app(eng))
        sid = open_session(c)
        open_session(c)                 # an idle second vehicle: the worker waits to batch
        th, res = _step_in_flight(c, eng, sid)
        assert eng.drain(timeout=10.0)
        th.join()
        assert res["r"].status_code == 200               # the in-flight step finished
        assert c.get("/readyz").status_code == 503
        assert c.get("/readyz").json()["status"] == "draining"
        _err(c.post("/v1/sessions", json={}), 503, "UNAVAILABLE",
             "server: draining, not accepting new sessions")
    finally:
        eng.stop()


def test_metrics_openapi_model(client):
    sid = open_session(client)
    client.post(f"/v1/sessions/{sid}/steps", json=json_step(0))
    client.get("/v1/sessions/nope")
    m = client.get("/metrics").text
    assert 'vldrive_requests_total{code="200",route="/v1/sessions/{session_id}/steps",transport="rest"}' in m
    assert 'vldrive_requests_total{code="404",route="/v1/sessions/{session_id}",transport="rest"}' in m
    for name in ("vldrive_step_queue_ms_bucket", "vldrive_step_model_ms_bucket",
                 "vldrive_step_total_ms_bucket", "vldrive_batch_size_bucket",
                 "vldrive_live_sessions"):
        assert name in m
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in ("/v1/sessions", "/v1/sessions/{session_id}", "/v1/sessions/{session_id}/steps",
              "/v1/sessions/{session_id}/instruction", "/v1/sessions/{session_id}/notice",
              "/v1/model", "/livez", "/readyz", "/metrics"):
        assert p in paths, p
    step_body = paths["/v1/sessions/{session_id}/steps"]["post"]["requestBody"]["content"]
    assert PROTO in step_body and "application/json" in step_body
    schemas = spec["components"]["schemas"]
    for model, fields in {"StepResponse": ["waypoints", "steer", "throttle", "brake",
                                           "end_probability", "kept_tokens", "timings"],
                          "Session": ["frames_seen", "cached_tokens", "memory_bytes"]}.items():
        for f in fields:
            assert f in schemas[model]["properties"], (model, f)
    info = client.get("/v1/model").json()
    assert info["preset"] == "vldrive-tiny"
    assert set(info["sensor_spec"]["cameras"]) == {"front", "left", "right", "rear"}
    assert info["sensor_spec"]["cameras"]["front"]["width"] == 200


def test_unhandled_error_is_a_counted_500(client, monkeypatch):
    eng = client.app.state.engine

    def broken(*a, **k):
        raise RuntimeError("boom")
    monkeypatch.setattr(eng, "get_session", broken)
    r = client.get("/v1/sessions/whatever")
    _err(r, 500, "INTERNAL", "internal error")
    assert ('vldrive_requests_total{code="500",route="/v1/sessions/{session_id}",'
            'transport="rest"} 1.0') in client.get("/metrics").text


def test_body_of_another_media_type_422(client):
    sid = open_session(client)
    r = client.post(f"/v1/sessions/{sid}/steps", content=json.dumps(json_step(0)),
                    headers={"content-type": "text/plain"})
    _err(r, 422, "INVALID_ARGUMENT", "content-type: must be application/json or "
                                     "application/x-protobuf, got 'text/plain'")
    assert client.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 0


def test_session_ids_stay_out_of_the_logs(client, caplog):
    import logging
    with caplog.at_level(logging.INFO, logger="vldrive.engine"):
        sid = open_session(client)
        client.delete(f"/v1/sessions/{sid}")
    assert caplog.records and sid not in caplog.text


def test_chunked_body_over_the_limit_413():
    eng = make_engine(max_body_bytes=200_000)
    try:
        c = TestClient(create_app(eng))
        sid = open_session(c)

        def chunks():                   # no Content-Length: the guard cannot see the size
            for _ in range(10):
                yield b" " * 100_000
        r = c.post(f"/v1/sessions/{sid}/steps", content=chunks(),
                   headers={"content-type": "application/json"})
        assert "content-length" not in {k.lower() for k in r.request.headers}
        _err(r, 413, "PAYLOAD_TOO_LARGE", "body: more than 200000 bytes (the limit)")
        assert c.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 0
    finally:
        eng.stop()
