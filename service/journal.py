"""The session journal in Redis: what any replica needs to rebuild a session exactly.

Opt-in (``vldrive serve --state-store redis://host:port/db``); without it sessions live in one
process only. With it, the engine writes every committed change of a session here before its
answer goes out, and a replica that does not hold a session (or holds an older version of it)
rebuilds it from here — see Engine._session.

Keys of one session ``sid`` (prefix ``vld``; all of them expire together, ``session_ttl_s``
after the session's last use on any replica):

    vld:{sid}:v   the journal version: 0 at create, +1 per committed step / text change.
                  The cheap check a replica makes before using its own copy; absent = the
                  session is closed or expired, for every replica.
    vld:{sid}:m   hash: owner (digest of the creating API key, "" when open), snap (the
                  version the snapshot is at)
    vld:{sid}:s   the snapshot: DriveSession.to_record() bytes
    vld:{sid}:l   list: DriveSession.take_deltas() bytes of each version after the snapshot
    vld:{sid}:a   JSON: the last few answers (frame_index → StepOutcome), for idempotent retries
    vld:live      sorted set: sid → expiry time (ms), the fleet-wide session limit

Trimming: every ``snapshot_every``-th version is written as a full snapshot that replaces the
snapshot and empties the list, so a session holds at most one snapshot plus
``snapshot_every − 1`` deltas (bench/results/journal.md has the bytes per step).

Every write is one Lua script (atomic in Redis): a step's write succeeds only if the version is
still the one this replica stepped from — so two replicas that both think they hold a session
cannot both commit the same version; the loser answers UNAVAILABLE and drops its copy (the
client's retry rebuilds from the journal). No pickle anywhere: tensors are safetensors bytes.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

from wire.errors import Code, ServiceError

PREFIX = "vld"

# KEYS: v m s l a live.  ARGV: owner snapshot ttl_ms sid now_ms max_sessions expiry_ms
_CREATE = """
redis.call('ZREMRANGEBYSCORE', KEYS[6], '-inf', ARGV[5])
if redis.call('ZCARD', KEYS[6]) >= tonumber(ARGV[6]) then return -1 end
if redis.call('EXISTS', KEYS[1]) == 1 then return -2 end
redis.call('SET', KEYS[1], 0)
redis.call('DEL', KEYS[2], KEYS[4])
redis.call('HSET', KEYS[2], 'owner', ARGV[1], 'snap', 0)
redis.call('SET', KEYS[3], ARGV[2])
redis.call('SET', KEYS[5], '{}')
for i = 1, 5 do redis.call('PEXPIRE', KEYS[i], ARGV[3]) end
redis.call('ZADD', KEYS[6], ARGV[7], ARGV[4])
return 0
"""

# KEYS: v m s l a live.  ARGV: expected blob is_snapshot answers ttl_ms sid expiry_ms
_APPEND = """
local cur = redis.call('GET', KEYS[1])
if not cur then return -1 end
if tonumber(cur) ~= tonumber(ARGV[1]) then return -2 end
local nv = tonumber(cur) + 1
if ARGV[3] == '1' then
  redis.call('SET', KEYS[3], ARGV[2])
  redis.call('DEL', KEYS[4])
  redis.call('HSET', KEYS[2], 'snap', nv)
else
  redis.call('RPUSH', KEYS[4], ARGV[2])
end
redis.call('SET', KEYS[1], nv)
redis.call('SET', KEYS[5], ARGV[4])
for i = 1, 5 do redis.call('PEXPIRE', KEYS[i], ARGV[5]) end
redis.call('ZADD', KEYS[6], ARGV[7], ARGV[6])
return nv
"""

# KEYS: v m s l a live.  ARGV: ttl_ms sid expiry_ms.  {version, owner}, TTL refreshed; nil
# if gone.
_TOUCH = """
local cur = redis.call('GET', KEYS[1])
if not cur then return false end
for i = 1, 5 do redis.call('PEXPIRE', KEYS[i], ARGV[1]) end
redis.call('ZADD', KEYS[6], ARGV[3], ARGV[2])
return {cur, redis.call('HGET', KEYS[2], 'owner') or ''}
"""


@dataclass
class Loaded:
    """A session as the journal holds it."""
    owner: str | None
    version: int
    snap_version: int
    snapshot: bytes
    deltas: list[bytes]
    answers: dict


def unavailable(what: str) -> ServiceError:
    return ServiceError(Code.UNAVAILABLE, f"state store: {what}; retry", retry_after_s=0.1)


class Journal:
    """The Redis side of the journal. Thread-safe (redis-py's pool); every call is one round
    trip. Redis errors become UNAVAILABLE (a retry may land on a healthy replica / store)."""

    def __init__(self, url: str, ttl_s: float, max_sessions: int, snapshot_every: int = 32):
        import redis                                   # the `server` extra; only when used

        self._redis_errors = (redis.RedisError, OSError)
        self.r = redis.Redis.from_url(url, socket_timeout=5.0, socket_connect_timeout=2.0,
                                      health_check_interval=30)
        self.url = url
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.max_sessions = max_sessions
        self.snapshot_every = max(1, snapshot_every)
        self._create = self.r.register_script(_CREATE)
        self._append = self.r.register_script(_APPEND)
        self._touch = self.r.register_script(_TOUCH)
        self.bytes_written = 0                         # blobs + answers, for the benchmark

    @staticmethod
    def keys(sid: str) -> list[str]:
        return [f"{PREFIX}:{sid}:{k}" for k in "vmsla"] + [f"{PREFIX}:live"]

    def _expiry(self) -> int:
        return int(time.time() * 1000) + self.ttl_ms

    def _call(self, what: str, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except self._redis_errors as e:
            raise unavailable(f"{what} failed ({type(e).__name__})") from None

    def ping(self) -> bool:
        try:
            return bool(self.r.ping())
        except self._redis_errors:
            return False

    def create(self, sid: str, owner: str | None, snapshot: bytes) -> None:
        now = int(time.time() * 1000)
        rc = self._call("create", self._create, keys=self.keys(sid),
                        args=[owner or "", snapshot, self.ttl_ms, sid, now, self.max_sessions,
                              now + self.ttl_ms])
        if rc == -1:
            raise ServiceError(Code.RESOURCE_EXHAUSTED,
                               f"sessions: limit of {self.max_sessions} live sessions reached",
                               retry_after_s=1.0)
        if rc == -2:
            raise ServiceError(Code.ABORTED, "session_id: already exists")
        self.bytes_written += len(snapshot)

    def version(self, sid: str) -> tuple[int, str | None] | None:
        """(journal version, owner) of the session, TTL refreshed (this is a use); None if it
        is gone (closed or expired, for every replica)."""
        v = self._call("version check", self._touch, keys=self.keys(sid),
                       args=[self.ttl_ms, sid, self._expiry()])
        return None if v is None else (int(v[0]), v[1].decode() or None)

    GONE, MOVED = -1, -2

    def append(self, items: list[tuple[str, int, bytes, bool, str]]) -> list[int | Exception]:
        """Write each (sid, version it was stepped from, blob, blob is a snapshot, answers
        JSON) in one pipeline; per item the new version (> 0), GONE (closed / expired), MOVED
        (another replica committed that version first) or the script's exception. Raises
        UNAVAILABLE if Redis cannot be reached (nothing is known to be written then)."""
        exp = self._expiry()

        def run():
            p = self.r.pipeline(transaction=False)
            for sid, ver, blob, snap, answers in items:
                self._append(keys=self.keys(sid),
                             args=[ver, blob, "1" if snap else "0", answers, self.ttl_ms, sid,
                                   exp], client=p)
            return p.execute(raise_on_error=False)

        out = []
        for (sid, ver, blob, snap, answers), rc in zip(items, self._call("write", run)):
            if not isinstance(rc, Exception):
                rc = int(rc)
                if rc > 0:
                    self.bytes_written += len(blob) + len(answers)
            out.append(rc)
        return out

    def load(self, sid: str) -> Loaded | None:
        """Everything of a session in one MULTI/EXEC (a consistent view), None if gone."""
        v, m, s, l, a, _ = self.keys(sid)

        def run():
            p = self.r.pipeline(transaction=True)
            p.get(v).hgetall(m).get(s).lrange(l, 0, -1).get(a)
            return p.execute()

        ver, meta, snap, deltas, answers = self._call("load", run)
        if ver is None or snap is None:
            return None
        ver, sv = int(ver), int(meta.get(b"snap", b"0"))
        if len(deltas) != ver - sv:
            raise unavailable(f"session journal inconsistent ({len(deltas)} deltas for "
                              f"versions {sv}..{ver})")
        owner = meta.get(b"owner", b"").decode() or None
        return Loaded(owner, ver, sv, snap, list(deltas), json.loads(answers or b"{}"))

    def close(self, sid: str) -> None:
        keys = self.keys(sid)

        def run():
            p = self.r.pipeline(transaction=True)
            p.delete(*keys[:5]).zrem(keys[5], sid)
            return p.execute()

        self._call("close", run)

    def live_sessions(self) -> int:
        def run():
            p = self.r.pipeline(transaction=True)
            p.zremrangebyscore(f"{PREFIX}:live", "-inf", int(time.time() * 1000))
            p.zcard(f"{PREFIX}:live")
            return p.execute()[1]

        return int(self._call("count", run))
