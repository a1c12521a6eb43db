"""Session store: create / get / close, TTL expiry, a live-session limit, one op in flight.

A store entry is the service's bookkeeping only — id, owner, timestamps, the in-flight and
closed flags — and a reference to the vehicle's `vldrive.session.DriveSession`, which holds
everything the model needs (caches, memory bank, controller, texts, window / stride, frame
counters) and which only the model changes (inside the engine's worker). Transports read
summaries. `busy` enforces one step (or text change) in flight per session: a second one is
rejected with ABORTED rather than interleaved.

With a journal (service/journal.py) this store is a cache of the sessions in Redis: the
engine inserts sessions it rebuilt (`insert`, outside the limit, which Redis then enforces
fleet-wide) and discards a copy it no longer trusts (`discard`).
"""
from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from vldrive.session import DriveSession

from wire.errors import Code, ServiceError


def key_matches(token: str, keys: str) -> bool:
    """Is the presented API key one of the server's? ``keys``: one key, or several separated
    by commas — one per client, each its own owner: a client sees only its own sessions.
    Constant time per key, compared as UTF-8 bytes (``hmac.compare_digest`` refuses non-ASCII
    str: a non-ASCII key answered 500)."""
    t = token.encode("utf-8", "surrogateescape")
    hit = False
    for k in keys.split(","):
        k = k.strip()
        hit |= bool(k) and hmac.compare_digest(t, k.encode("utf-8", "surrogateescape"))
    return hit


def owner_of(api_key: str | None) -> str | None:
    """Sessions remember a digest of the key that created them, never the key itself."""
    return None if api_key is None else hashlib.sha256(api_key.encode()).hexdigest()


@dataclass
class Session:
    id: str
    owner: str | None                        # digest of the API key that created it
    core: DriveSession                       # the vehicle's model-side session
    created: float = 0.0
    last_used: float = 0.0
    busy: bool = False                       # an operation is in flight
    closed: bool = False
    # the last few answers by frame index: a retried step gets its answer again (engine.step)
    answers: OrderedDict = field(default_factory=OrderedDict)
    version: int = 0                         # journal version this copy is at (with a journal)
    snap_version: int = 0                    # the journal's snapshot version

    def summary(self, now: float) -> dict:
        c = self.core
        return {
            "session_id": self.id,
            "vehicle_id": c.vehicle_id,
            "instruction": c.instruction,
            "notices": list(c.notices),
            "frames_seen": c.frames_seen,
            "last_frame_index": c.last_frame_index,
            "cached_frames": c.cached_frames,
            "cached_tokens": c.cached_tokens,
            "memory_bytes": c.nbytes(),
            "age_s": round(now - self.created, 3),
            "idle_s": round(now - self.last_used, 3),
            "options": {"frame_window": c.frame_window,
                        "lm_frame_stride": c.lm_frame_stride},
        }


class SessionStore:
    def __init__(self, max_sessions: int, ttl_s: float, clock=time.monotonic,
                 on_expire=None):
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self.clock = clock
        self.on_expire = on_expire            # callback(n) for metrics
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self.accepting = True

    def __len__(self) -> int:
        return len(self._sessions)

    def _sweep_locked(self, now: float) -> int:
        dead = [s for s in self._sessions.values()
                if not s.busy and now - s.last_used > self.ttl_s]
        for s in dead:
            s.closed = True
            del self._sessions[s.id]
        if dead and self.on_expire:
            self.on_expire(len(dead))
        return len(dead)

    def sweep(self) -> int:
        with self._lock:
            return self._sweep_locked(self.clock())

    def add(self, make_session) -> Session:
        """make_session(session_id, now) → Session; inserted if there is room."""
        with self._lock:
            if not self.accepting:
                raise ServiceError(Code.UNAVAILABLE, "server: draining, not accepting new sessions")
            now = self.clock()
            self._sweep_locked(now)
            if len(self._sessions) >= self.max_sessions:
                raise ServiceError(Code.RESOURCE_EXHAUSTED,
                                   f"sessions: limit of {self.max_sessions} live sessions reached",
                                   retry_after_s=1.0)
            sid = secrets.token_urlsafe(18)       # 144 random bits: unguessable
            s = make_session(sid, now)
            self._sessions[sid] = s
            return s

    def get(self, session_id: str, owner: str | None) -> Session:
        with self._lock:
            now = self.clock()
            s = self._sessions.get(session_id)
            if s is not None and not s.busy and now - s.last_used > self.ttl_s:
                self._sweep_locked(now)
                s = None
            # someone else's session looks exactly like a missing one
            if s is None or s.owner != owner:
                raise ServiceError(Code.NOT_FOUND, f"session_id: no session {session_id!r}",
                                   field="session_id")
            return s

    def acquire(self, session_id: str, owner: str | None) -> Session:
        """Get and mark busy (one operation in flight); release() when done."""
        s = self.get(session_id, owner)
        with self._lock:
            if s.closed:
                raise ServiceError(Code.NOT_FOUND, f"session_id: no session {session_id!r}",
                                   field="session_id")
            if s.busy:
                raise ServiceError(Code.ABORTED,
                                   "session_id: another request for this session is in flight")
            s.busy = True
            s.last_used = self.clock()
            return s

    def release(self, s: Session) -> None:
        with self._lock:
            s.busy = False
            s.last_used = self.clock()

    def close(self, session_id: str, owner: str | None) -> Session:
        s = self.get(session_id, owner)
        with self._lock:
            if s.busy:
                raise ServiceError(Code.ABORTED,
                                   "session_id: a request for this session is in flight")
            s.closed = True
            self._sessions.pop(s.id, None)
            return s

    def peek(self, session_id: str) -> Session | None:
        """The local entry, no owner / TTL check (the journal path checks both itself)."""
        with self._lock:
            return self._sessions.get(session_id)

    def insert(self, s: Session) -> Session:
        """Put a rebuilt session in (replacing an idle older copy); the one now held."""
        with self._lock:
            old = self._sessions.get(s.id)
            if old is not None and old.busy:
                raise ServiceError(Code.ABORTED,
                                   "session_id: another request for this session is in flight")
            if old is not None:
                old.closed = True
            self._sessions[s.id] = s
            return s

    def discard(self, s: Session) -> None:
        """Forget this copy (if it is still the one held): the journal has the session."""
        with self._lock:
            if self._sessions.get(s.id) is s:
                del self._sessions[s.id]

    def touch(self, s: Session) -> None:
        with self._lock:
            s.last_used = self.clock()

    def all(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())
