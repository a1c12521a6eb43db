"""The live view: the latest state of every session, streamed to a page (`/ui`).

The engine calls `LiveState.observe(session, front, outcome)` after each answered step (one of
`Engine.observers`); that runs on the model's worker thread, so it only copies a few fields and
keeps a reference to the front camera's bytes as received — no decoding there. Everything else
happens in the requests of whoever watches:

* ``GET /v1/live/sessions``: a JSON snapshot of the caller's live sessions (owner = the API key,
  as for every other session call);
* ``GET /v1/live/stream``: server-sent events (``text/event-stream``), one ``snapshot`` event
  every `period_s` carrying the sessions that changed since the previous event and the ids of
  all live ones (so closed sessions drop out); a ``: keep-alive`` comment when nothing changed;
* ``GET /v1/live/sessions/{key}/thumb.jpg``: the front camera's thumbnail (at most 160×120,
  JPEG q70), encoded on first request and cached. Throttled: the image kept for it is renewed
  at most once per `thumb_period_s` per vehicle (1 s), and the stream's ``thumb`` counter tells
  the page when to fetch a new one, so a 100-vehicle load test costs ≤ 100 small JPEGs a second
  and only for the rows a page shows;
* ``GET /ui``: the page itself (service/ui/index.html), static and open: it asks for the key
  (or takes ``?key=`` from its URL, kept in the browser's local storage) and sends it as a
  Bearer header to the endpoints above, which sit under ``/v1/`` behind the server's API key.

Sessions are named by `log_id` (a digest, as the logs name them): the session id itself lets
whoever holds it step the session, so it is not published.
"""
from __future__ import annotations

import asyncio
import io
import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, Response, StreamingResponse

from wire.errors import Code, ServiceError

from .engine import Engine, StepOutcome, log_id

UI_DIR = Path(__file__).with_name("ui")
THUMB_SIZE = (160, 120)


@dataclass
class _Entry:
    key: str
    session_id: str
    owner: str | None
    version: int = 0                   # bumped by every observed step
    state: dict = field(default_factory=dict)
    front: object = None               # the ImageInput kept for the thumbnail
    front_at: float = float("-inf")
    thumb: int = 0                     # bumped when `front` is renewed
    thumb_jpeg: bytes | None = None    # the encoded thumbnail of `front` (lazily)


class LiveState:
    """Latest state per session, for the live view. Thread-safe.

    Front images are kept (one per session, renewed at most every `thumb_period_s`) only while
    someone watches — a snapshot, stream event or thumbnail asked for in the last `watch_s`
    seconds — so a server nobody watches holds no images and does no more than copy a few
    fields per step."""

    def __init__(self, engine: Engine, thumb_period_s: float = 1.0, period_s: float = 0.5,
                 watch_s: float = 10.0, clock=time.monotonic):
        self.engine = engine
        self.thumb_period_s = thumb_period_s
        self.period_s = period_s
        self.watch_s = watch_s
        self.clock = clock
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}            # by session id
        self._watched_until = float("-inf")

    # -- the engine's side (worker thread: cheap)
    def observe(self, session, front, outcome: StepOutcome) -> None:
        now = self.clock()
        core = session.core
        state = {
            "key": None, "vehicle_id": core.vehicle_id, "frame_index": outcome.frame_index,
            "waypoints": [[round(x, 3), round(y, 3)] for x, y in outcome.waypoints],
            "steer": round(outcome.steer, 4), "throttle": round(outcome.throttle, 4),
            "brake": outcome.brake, "end_probability": round(outcome.end_probability, 4),
            "kept_tokens": outcome.kept_tokens, "batch_size": outcome.batch_size,
            "queue_ms": outcome.queue_ms, "model_ms": outcome.model_ms,
            "total_ms": outcome.total_ms, "instruction": core.instruction,
            "notices": list(core.notices), "frames_seen": core.frames_seen,
        }
        with self._lock:
            e = self._entries.get(session.id)
            if e is None:
                e = self._entries[session.id] = _Entry(log_id(session.id), session.id,
                                                       session.owner)
            state["key"] = e.key
            e.version += 1
            e.state = state
            state["updated"] = now
            if now >= self._watched_until:
                e.front, e.thumb_jpeg = None, None          # nobody watches: keep no image
            elif front is not None and now - e.front_at >= self.thumb_period_s:
                e.front, e.front_at, e.thumb_jpeg = front, now, None
                e.thumb += 1
            state["thumb"] = e.thumb if e.front is not None else 0
            stale = len(self._entries) > len(self.engine.store)
        if stale:                    # sessions closed / expired since: drop their entries
            self._prune()

    def _prune(self) -> None:
        open_ids = {s.id for s in self.engine.store.all()}
        with self._lock:
            for sid in [sid for sid in self._entries if sid not in open_ids]:
                del self._entries[sid]

    # -- the watchers' side
    def _live(self, owner: str | None) -> list[_Entry]:
        """The caller's entries whose session is still open (closed / expired ones dropped);
        being asked counts as being watched."""
        self._prune()
        with self._lock:
            self._watched_until = self.clock() + self.watch_s
            return [e for e in self._entries.values() if e.owner == owner]

    def snapshot(self, owner: str | None, since: dict[str, int] | None = None) -> dict:
        """{"sessions": [changed states], "ids": [every live key], "now"}; `since` maps keys
        to the versions already sent (updated in place)."""
        now = self.clock()
        out, ids = [], []
        for e in sorted(self._live(owner), key=lambda e: (e.state.get("vehicle_id", ""), e.key)):
            ids.append(e.key)
            if since is not None and since.get(e.key) == e.version:
                continue
            if since is not None:
                since[e.key] = e.version
            st = dict(e.state)
            st["age_s"] = round(now - st.pop("updated"), 3)
            out.append(st)
        if since is not None:
            for k in [k for k in since if k not in set(ids)]:
                del since[k]
        return {"sessions": out, "ids": ids, "total": len(ids)}

    def thumbnail(self, owner: str | None, key: str) -> bytes:
        e = next((e for e in self._live(owner) if e.key == key), None)
        if e is None:
            raise ServiceError(Code.NOT_FOUND, f"key: no live session {key!r}", field="key")
        with self._lock:
            front, jpeg, thumb = e.front, e.thumb_jpeg, e.thumb
        if jpeg is not None:
            return jpeg
        if front is None:
            raise ServiceError(Code.NOT_FOUND, f"key: session {key!r} has no image yet",
                               field="key")
        jpeg = _thumbnail(front)
        with self._lock:
            if e.thumb == thumb:
                e.thumb_jpeg = jpeg
        return jpeg


def _thumbnail(img) -> bytes:
    """An ImageInput (encoded JPEG / PNG or raw RGB) → a small JPEG."""
    from PIL import Image
    if img.encoded:
        im = Image.open(io.BytesIO(img.encoded))
        im.draft("RGB", THUMB_SIZE)                      # JPEG: decode at a reduced scale
        im = im.convert("RGB")
    else:
        mode = {1: "L", 3: "RGB", 4: "RGBA"}.get(img.channels, "RGB")
        im = Image.frombytes(mode, (img.width, img.height), img.raw).convert("RGB")
    im.thumbnail(THUMB_SIZE)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=70)
    return buf.getvalue()


def install(app: FastAPI, engine: Engine, **kw) -> LiveState:
    """Add the live view's routes to the REST app and observe the engine's steps."""
    live = LiveState(engine, **kw)
    engine.observers.append(live.observe)
    app.state.live = live

    @app.get("/ui", summary="The live view (a page; it asks for the API key)",
             include_in_schema=False)
    async def ui():
        return FileResponse(UI_DIR / "index.html", media_type="text/html")

    @app.get("/v1/live/sessions", summary="Live view: the latest state of each session",
             include_in_schema=False)
    async def sessions(request: Request):
        return Response(json.dumps(live.snapshot(request.state.owner)),
                        media_type="application/json")

    @app.get("/v1/live/sessions/{key}/thumb.jpg", include_in_schema=False,
             summary="Live view: the front camera's latest thumbnail (throttled)")
    async def thumb(key: str, request: Request):
        jpeg = await run_in_threadpool(live.thumbnail, request.state.owner, key)
        return Response(jpeg, media_type="image/jpeg", headers={"cache-control": "no-store"})

    @app.get("/v1/live/stream", include_in_schema=False,
             summary="Live view: server-sent events, one snapshot of changes per period")
    async def stream(request: Request):
        owner = request.state.owner

        async def events():
            sent: dict[str, int] = {}
            last_ids = None
            # (a draining server ends the stream: shutdown need not wait for the watchers)
            while not engine.draining and not await request.is_disconnected():
                snap = live.snapshot(owner, sent)
                if snap["sessions"] or snap["ids"] != last_ids:
                    last_ids = snap["ids"]
                    yield f"event: snapshot\ndata: {json.dumps(snap)}\n\n"
                else:
                    yield ": keep-alive\n\n"
                await asyncio.sleep(live.period_s)
        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"cache-control": "no-store",
                                          "x-accel-buffering": "no"})

    return live
