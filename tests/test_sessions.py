"""The service's session store (service/sessions.py): ids, owners, the live-session limit,
TTL expiry, one operation in flight, close, draining; API keys; a store entry's summary read
from the core session it refers to. (The core session itself: tests/test_session.py.)"""
import pytest

from service.sessions import Session, SessionStore, key_matches, owner_of
from vldrive.session import DriveSession
from wire.errors import Code, ServiceError


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def make(sid, now, owner="alice"):
    return Session(sid, owner, DriveSession(1, 2, frame_window=3, lm_frame_stride=2),
                   created=now, last_used=now)


def code(excinfo):
    return excinfo.value.code


def test_session_keeps_only_bookkeeping_and_the_core():
    # answers: the service's replies kept for retried steps; version / snap_version: where the
    # journal is (issue 12) — bookkeeping, the model state stays in the core
    assert set(Session.__dataclass_fields__) == {"id", "owner", "core", "created", "last_used",
                                                 "busy", "closed", "answers", "version",
                                                 "snap_version"}


def test_add_get_limit_and_owner():
    clock, expired = Clock(), []
    st = SessionStore(max_sessions=2, ttl_s=10, clock=clock, on_expire=expired.append)
    a = st.add(make)
    b = st.add(make)
    assert len(st) == 2 and a.id != b.id and len(a.id) >= 22
    with pytest.raises(ServiceError) as e:
        st.add(make)
    assert code(e) == Code.RESOURCE_EXHAUSTED and e.value.retry_after_s == 1.0
    assert st.get(a.id, "alice") is a
    for sid, owner in ((a.id, "bob"), (a.id, None), ("nope", "alice")):
        with pytest.raises(ServiceError) as e:        # someone else's = a missing one
            st.get(sid, owner)
        assert code(e) == Code.NOT_FOUND and e.value.field == "session_id"
    assert sorted(s.id for s in st.all()) == sorted([a.id, b.id]) and expired == []


def test_ttl_expiry_spares_busy_sessions():
    clock, expired = Clock(), []
    st = SessionStore(max_sessions=4, ttl_s=10, clock=clock, on_expire=expired.append)
    idle, busy = st.add(make), st.add(make)
    st.acquire(busy.id, "alice")
    clock.t += 11
    with pytest.raises(ServiceError) as e:
        st.get(idle.id, "alice")                     # expired on access
    assert code(e) == Code.NOT_FOUND and idle.closed
    assert st.get(busy.id, "alice") is busy          # in flight: never expired
    st.release(busy)
    assert st.sweep() == 0                           # release counts as use
    clock.t += 11
    assert st.sweep() == 1 and len(st) == 0 and expired == [1, 1]


def test_one_operation_in_flight_and_close():
    clock = Clock()
    st = SessionStore(max_sessions=4, ttl_s=10, clock=clock)
    s = st.add(make)
    clock.t += 3
    assert st.acquire(s.id, "alice") is s and s.busy and s.last_used == 103.0
    with pytest.raises(ServiceError) as e:
        st.acquire(s.id, "alice")
    assert code(e) == Code.ABORTED
    with pytest.raises(ServiceError) as e:
        st.close(s.id, "alice")
    assert code(e) == Code.ABORTED
    st.release(s)
    assert not s.busy
    assert st.close(s.id, "alice") is s and s.closed and len(st) == 0
    with pytest.raises(ServiceError) as e:
        st.acquire(s.id, "alice")
    assert code(e) == Code.NOT_FOUND


def test_draining_refuses_new_sessions():
    st = SessionStore(max_sessions=4, ttl_s=10, clock=Clock())
    st.accepting = False
    with pytest.raises(ServiceError) as e:
        st.add(make)
    assert code(e) == Code.UNAVAILABLE and len(st) == 0


def test_summary_reads_the_core_session():
    clock = Clock()
    s = make("sid-1", clock())
    c = s.core
    c.vehicle_id, c.instruction, c.notices = "ego-7", "Turn left.", ["Stop."]
    c.frames_seen, c.last_frame_index = 4, 12
    d = s.summary(clock() + 2.5)
    assert d == {"session_id": "sid-1", "vehicle_id": "ego-7", "instruction": "Turn left.",
                 "notices": ["Stop."], "frames_seen": 4, "last_frame_index": 12,
                 "cached_frames": 0, "cached_tokens": 0, "memory_bytes": 0, "age_s": 2.5,
                 "idle_s": 2.5, "options": {"frame_window": 3, "lm_frame_stride": 2}}
    d["notices"].append("x")
    assert c.notices == ["Stop."]                    # a copy, not the session's list


def test_api_keys_and_owners():
    assert key_matches("k2", "k1, k2 ,k3") and not key_matches("k", "k1,k2")
    assert not key_matches("", "k1,,k2")             # an empty entry matches nothing
    assert key_matches("clé", "clé")                 # non-ASCII compared as UTF-8
    assert owner_of(None) is None and owner_of("k1") != owner_of("k2")
    assert "k1" not in owner_of("k1") and len(owner_of("k1")) == 64
