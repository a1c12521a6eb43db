"""The session journal in Redis (service/journal.py, issue 12): sessions that survive their
replica, idempotent steps — with a real redis-server (tests/redis_helpers.py).

Two engines sharing one Redis stand for two replicas. "Exact" means exact: every field of the
answers and every tensor of the DriveSessions (unused ring rows included) equal.
"""
import time

import grpc
import pytest
from fastapi.testclient import TestClient

from model_helpers import assert_same, snapshot
from redis_helpers import redis_server  # noqa: F401  (the fixture)
from service.engine import StepOutcome
from service.grpc_server import build_server
from service.journal import Journal
from service.rest import create_app
from service.sessions import owner_of
from wire.errors import Code, ServiceError
from wire.v1 import policy_pb2 as pb
from wire.v1 import policy_pb2_grpc as pb_grpc

from service_helpers import json_step, make_engine, proto_step, step_input

INSTR = "Turn left at the next intersection."
ALICE = owner_of("alice-key")


def answer(o: StepOutcome) -> dict:
    """An answer without what depends on the moment (timings, batch size)."""
    d = o.to_json()
    for k in ("batch_size", "queue_ms", "model_ms", "total_ms"):
        d.pop(k)
    return d


def state(eng, sid):
    return snapshot(eng.store.peek(sid).core)


def code(e) -> Code:
    return e.value.code


@pytest.fixture()
def redis(redis_server):
    redis_server.flush()
    return redis_server


@pytest.fixture()
def pair(redis):
    """Two replicas on one Redis (snapshots every 4 versions: snapshot + deltas both used)."""
    a = make_engine(state_store=redis.url, state_snapshot_every=4)
    b = make_engine(state_store=redis.url, state_snapshot_every=4)
    yield a, b
    a.stop(), b.stop()


def run(eng, sid, t, owner=None, end=False, **kw):
    """Step frame t (end=True forces P(end) over its threshold: the end-of-instruction
    clearing)."""
    thr = eng.model.cfg.end_threshold
    if end:
        eng.model.cfg.end_threshold = 1e-6
    try:
        return eng.step(sid, owner, step_input(t, speed=2.0 + 0.1 * t, **kw)).result(30)
    finally:
        eng.model.cfg.end_threshold = thr


SCRIPT = {3: {"instruction": "Go straight at the next intersection."},
          5: {"notice": "Watch the cyclist."}, 12: {"notice": "A pedestrian."}}
ENDS = {7, 14}


def drive(eng, sid, frames, between=None):
    outs = []
    for t in frames:
        if between and t in between:
            eng.add_notice(sid, None, between[t])
        outs.append(run(eng, sid, t, end=t in ENDS, **SCRIPT.get(t, {})))
    return outs


def test_journal_on_and_off_answer_identically(redis):
    off = make_engine()
    on = make_engine(state_store=redis.url, state_snapshot_every=3)
    try:
        outs = []
        for eng in (off, on):
            sid = eng.create_session(None, "car", INSTR, frame_window=3,
                                     lm_frame_stride=1)["session_id"]
            # the seed of a session comes from its id: give both the same one
            core = eng.store.peek(sid).core
            core.seed = 12345
            if eng.journal is not None:        # … and journal the change (a test-only edit)
                eng.journal.r.set(Journal.keys(sid)[2], core.to_record())
            outs.append([answer(o) for o in drive(eng, sid, range(10), {6: "Slow down."})])
        for a, b in zip(*outs):
            a.pop("session_id"), b.pop("session_id")
        assert outs[0] == outs[1]
    finally:
        off.stop(), on.stop()


def test_rebuilt_session_is_bit_identical_and_steps_on_alike(pair, redis):
    a, b = pair
    sid = a.create_session(None, "car", INSTR, frame_window=3, lm_frame_stride=1)["session_id"]
    outs = drive(a, sid, range(10), {6: "Slow down."})
    assert any(o.end_fired for o in outs) and a.get_session(sid, None)["cached_frames"] == 2
    # B holds a copy in a second database: A and B then step on independently
    r = redis.client
    for k in Journal.keys(sid)[:5]:
        assert r.copy(k, k, destination_db=1)
    b.journal = Journal(redis.url[:-1] + "1", b.settings.session_ttl_s, 8, 4)
    b.journal.r.zadd("vld:live", {sid: int(time.time() * 1000) + 60_000})
    assert b.store.peek(sid) is None
    got, want = b.get_session(sid, None), a.get_session(sid, None)     # rebuilt here
    for d in (got, want):
        d.pop("age_s"), d.pop("idle_s")
    assert got == want
    assert_same(state(b, sid), state(a, sid))
    rec = b.journal.load(sid)
    assert rec.snap_version > 0 and rec.deltas           # a snapshot and deltas since
    xs = drive(a, sid, range(10, 16))
    ys = drive(b, sid, range(10, 16))
    assert [answer(o) for o in xs] == [answer(o) for o in ys]
    assert any(o.end_fired for o in xs)
    assert_same(state(b, sid), state(a, sid))


def test_any_replica_steps_any_session_and_a_stale_copy_reloads(pair):
    a, b = pair
    sid = a.create_session(None, "", INSTR)["session_id"]
    run(a, sid, 0)
    run(b, sid, 1)                                # B rebuilds it from the journal
    run(a, sid, 2)                                # A's copy is older than the journal: reloads
    for eng in (a, b):
        s = eng.get_session(sid, None)
        assert (s["frames_seen"], s["last_frame_index"]) == (3, 2)
    assert a.store.peek(sid).version == 3


def test_retried_step_answered_once_on_either_replica(pair):
    a, b = pair
    sid = a.create_session(None, "", INSTR)["session_id"]
    first = run(a, sid, 5)
    assert a.step(sid, None, step_input(5)).result(5) is first       # the kept answer
    again = run(b, sid, 5)                        # another replica: from the journal
    assert answer(again) == answer(first) and again.total_ms == first.total_ms
    assert b.get_session(sid, None)["frames_seen"] == 1
    with pytest.raises(ServiceError) as e:
        run(b, sid, 4)                            # older, never applied
    assert code(e) == Code.FAILED_PRECONDITION


def test_idempotent_retry_over_rest_and_grpc(pair):
    a, b = pair
    rest_a, rest_b = TestClient(create_app(a)), TestClient(create_app(b))
    sid = rest_a.post("/v1/sessions", json={"instruction": INSTR}).json()["session_id"]
    r1 = rest_a.post(f"/v1/sessions/{sid}/steps", json=json_step(0))
    r2 = rest_a.post(f"/v1/sessions/{sid}/steps", json=json_step(0))
    r3 = rest_b.post(f"/v1/sessions/{sid}/steps", json=json_step(0))
    assert r1.status_code == r2.status_code == r3.status_code == 200
    assert r1.json() == r2.json() == r3.json()
    assert rest_b.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 1
    server, port, _ = build_server(b, "127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            stub = pb_grpc.PolicyStub(ch)
            s1 = stub.Step(proto_step(1, session_id=sid))
            s2 = stub.Step(proto_step(1, session_id=sid))
            assert s1 == s2
        r4 = rest_a.post(f"/v1/sessions/{sid}/steps", json=json_step(1))
        assert r4.status_code == 200 and r4.json()["timings"]["total_ms"] == pytest.approx(
            s1.timings.total_ms, abs=1e-3)
        assert rest_a.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 2
    finally:
        server.stop(0)


def test_closed_session_is_gone_for_every_replica(pair):
    a, b = pair
    sid = a.create_session(None, "", INSTR)["session_id"]
    run(a, sid, 0)
    b.get_session(sid, None)                      # B holds a copy now
    a.close_session(sid, None)
    for call in (lambda: b.get_session(sid, None), lambda: run(b, sid, 1),
                 lambda: b.add_notice(sid, None, "x"), lambda: b.close_session(sid, None),
                 lambda: run(a, sid, 1)):
        with pytest.raises(ServiceError) as e:
            call()
        assert code(e) == Code.NOT_FOUND
    assert b.store.peek(sid) is None


def test_another_keys_session_is_not_found_on_the_other_replica(pair):
    a, b = pair
    sid = a.create_session(ALICE, "", INSTR)["session_id"]
    for owner in (owner_of("bob-key"), None):
        for call in (lambda: b.get_session(sid, owner), lambda: run(b, sid, 0, owner),
                     lambda: b.close_session(sid, owner)):
            with pytest.raises(ServiceError) as e:
                call()
            assert code(e) == Code.NOT_FOUND
    assert b.store.peek(sid) is None              # nothing rebuilt for a stranger
    assert run(b, sid, 0, ALICE).frame_index == 0


def test_session_limit_and_ttl_hold_across_replicas(redis):
    a = make_engine(state_store=redis.url, max_sessions=2, session_ttl_s=1.0)
    b = make_engine(state_store=redis.url, max_sessions=2, session_ttl_s=1.0)
    try:
        s1 = a.create_session(None, "", INSTR)["session_id"]
        b.create_session(None, "", INSTR)
        with pytest.raises(ServiceError) as e:
            a.create_session(None, "", INSTR)
        assert code(e) == Code.RESOURCE_EXHAUSTED
        assert 0 < redis.client.pttl(f"vld:{s1}:v") <= 1000
        for _ in range(3):                        # used on B: its TTL is refreshed for all
            time.sleep(0.5)
            run(b, s1, _)
        a.get_session(s1, None)
        time.sleep(1.3)                           # idle past the TTL: gone, the slot free
        with pytest.raises(ServiceError) as e:
            b.get_session(s1, None)
        assert code(e) == Code.NOT_FOUND
        a.create_session(None, "", INSTR)
        assert a.journal.live_sessions() == 1
    finally:
        a.stop(), b.stop()


def test_a_write_that_lost_a_race_answers_unavailable_and_the_retry_rebuilds(redis):
    # A's worker waits up to 600 ms to fill a batch (two live sessions, one stepping), so B
    # can commit the same session's next version in between: A's write must then lose
    a = make_engine(state_store=redis.url, max_wait_ms=600.0, max_batch=4)
    b = make_engine(state_store=redis.url)
    try:
        sid = a.create_session(None, "", INSTR)["session_id"]
        a.create_session(None, "", INSTR)
        run(a, sid, 0)
        fut = a.step(sid, None, step_input(1))          # version check passed: v1
        time.sleep(0.05)
        run(b, sid, 1)                                  # B commits v2 first
        with pytest.raises(ServiceError) as e:
            fut.result(10)
        assert code(e) == Code.UNAVAILABLE and a.store.peek(sid) is None
        out = a.step(sid, None, step_input(1)).result(10)   # the retry: B's answer
        assert answer(out) == answer(b.store.peek(sid).answers[1])
        s = a.get_session(sid, None)
        assert (s["frames_seen"], s["last_frame_index"]) == (2, 1)
    finally:
        a.stop(), b.stop()


def test_readyz_says_when_the_state_store_is_unreachable():
    # a replica that cannot reach its journal would answer every journalled session 503: it
    # reports not ready, so the proxy's health check takes it out (and back once Redis is up)
    from fastapi.testclient import TestClient

    from redis_helpers import RedisServer
    from service.rest import create_app
    own = RedisServer()                        # its own server: this test stops it
    eng = make_engine(state_store=own.url)
    try:
        c = TestClient(create_app(eng))
        r = c.get("/readyz")
        assert r.status_code == 200 and r.json()["status"] == "ready"
        own.proc.kill()
        own.proc.wait(10)
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json() == {"status": "state store unreachable"}
        assert c.get("/livez").status_code == 200        # alive, just not ready
    finally:
        eng.stop()
        own.stop()
