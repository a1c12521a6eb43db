"""The engine: the only code that calls the model.

Transports call the public methods here (create / get / close a session, set an instruction,
add a notice, step). Validation and sensor decoding happen in the caller's thread, before any
session is touched; work then goes onto one bounded queue. A single worker thread owns the
model: it gathers pending steps of different sessions into one batch (up to `max_batch`,
waiting at most `max_wait_ms` for more, never past a held step's deadline, and no longer once
every live session is in flight or a session closes), drops steps whose deadline passed before
they could start, runs encoder → CCDP → MEFA → LM step → heads batched with ragged kept counts, then each
vehicle's PID controller, and resolves the callers' futures.

A session has at most one operation in flight (SessionStore.acquire); a rejected request never
reaches the worker, so it leaves the session exactly as it was. The engine never changes a
session's model state itself: a frame's instruction / notice and the speed for the controller
go to `VLDrive.step` with the frame, which commits each session only if its step succeeded (a
failed step leaves it, texts included, exactly as it was). A client that goes away mid-step
changes nothing: the step completes or is dropped as a whole, and the next frame must carry a
larger frame index either way.

Idempotent steps: a session keeps its last few answers by frame index, so a step retried with
a frame index already applied gets the same answer back, never a second application (an older
index stays FAILED_PRECONDITION).

With a journal (``--state-store redis://…``, service/journal.py) every committed change of a
session — a step, a text change, its creation — is written to Redis before its answer goes
out, and a session this process does not hold, or holds at an older version than the
journal's (one cheap version check per request), is rebuilt from there first: any replica can
serve any session. A write that fails (Redis unreachable, or another replica committed the
same version first) drops this process's copy and answers UNAVAILABLE; the client's retry
rebuilds the session from the journal, where that frame was not applied.
"""
from __future__ import annotations

import hashlib
import logging
import os
import json
import threading
import time
from collections import OrderedDict, deque
from concurrent.futures import Future
from dataclasses import dataclass, field

import torch

from vldrive.errors import FieldError
from vldrive.model import VLDrive
from vldrive.session import EMPTY_TEXT, DriveSession, Text
from vldrive.sensors import FrameInput, SensorCodec
from vldrive.synthetic import synthetic_sensors
from vldrive.tokenizer import InstructionTokenizer
from wire.errors import Code, ServiceError, invalid

from .metrics import Metrics
from .sessions import Session, SessionStore
from .settings import ServerSettings

log = logging.getLogger("vldrive.engine")

KEEP_ANSWERS = 4            # answers a session keeps for retried steps (newest frame indices)
_START_MARGIN_S = 0.005     # a batch-filling wait ends this long before a held frame's deadline


def log_id(session_id: str) -> str:
    """What logs show of a session id: a digest. The id itself lets whoever holds it (and
    the API key) step the session, so it stays out of log files."""
    return "s-" + hashlib.sha256(session_id.encode()).hexdigest()[:12]


@dataclass
class StepInput:
    frame_index: int
    timestamp: float
    frame: FrameInput
    instruction: bytes | str | None = None
    notice: bytes | str | None = None
    deadline_ms: float = 0.0


@dataclass
class StepOutcome:
    session_id: str
    frame_index: int
    waypoints: list[tuple[float, float]]
    steer: float
    throttle: float
    brake: bool
    end_probability: float
    end_fired: bool
    kept_tokens: int
    committed: bool
    batch_size: int
    queue_ms: float
    model_ms: float
    total_ms: float

    def to_json(self) -> dict:
        """Every field as JSON (floats round-trip exactly): the journal's copy of an answer."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_json(cls, d: dict) -> "StepOutcome":
        return cls(**{**d, "waypoints": [tuple(w) for w in d["waypoints"]]})


def _not_found(session_id: str) -> ServiceError:
    return ServiceError(Code.NOT_FOUND, f"session_id: no session {session_id!r}",
                        field="session_id")


@dataclass
class _StepJob:
    session: Session
    frame: dict
    speed: float
    frame_index: int
    instruction: Text | None
    notice: Text | None
    received: float
    deadline: float
    future: Future = field(default_factory=Future)
    enqueued: float = 0.0
    front: object = None         # the front camera as received (for observers)


@dataclass
class _TextJob:
    session: Session
    kind: str                    # "instruction" | "notice"
    text: Text
    future: Future = field(default_factory=Future)


class Engine:
    def __init__(self, model: VLDrive, tokenizer: InstructionTokenizer,
                 settings: ServerSettings, metrics: Metrics | None = None, clock=time.monotonic):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.clock = clock
        self.codec = SensorCodec(model.cfg)
        self.journal = None
        local_limit = settings.max_sessions
        if settings.state_store:
            from .journal import Journal

            self.journal = Journal(settings.state_store, settings.session_ttl_s,
                                   settings.max_sessions, settings.state_snapshot_every)
            # the store is then a cache of the journal's sessions (it also holds copies of
            # sessions other replicas serve now, until they idle out): Redis counts the limit
            local_limit = 1 << 40
        self.store = SessionStore(local_limit, settings.session_ttl_s, clock=clock,
                                  on_expire=self.metrics.evictions.inc)
        self._device = next(model.parameters()).device
        self._queue: deque = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._inflight = 0                   # jobs taken off the queue, not yet finished
        self.ready = threading.Event()
        self._threads: list[threading.Thread] = []
        self._stopped = threading.Event()
        self.worker_batches = [0] * settings.resolved_workers()     # batches each worker has run
        self._warm = threading.Barrier(settings.resolved_workers())
        # called (session, front ImageInput, StepOutcome) on the worker after each answered
        # step (the live view, service/live.py): must be cheap and must not raise
        self.observers: list = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Engine":
        t = threading.Thread(target=self._reap, name="vldrive-reaper", daemon=True)
        t.start()
        self._threads.append(t)
        for i in range(self.settings.resolved_workers()):
            t = threading.Thread(target=self._run, args=(i,), name=f"vldrive-engine-{i}",
                                 daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _reap(self) -> None:
        """Expire idle sessions on time, not only when another request happens to sweep."""
        period = min(1.0, max(0.05, self.settings.session_ttl_s / 4))
        while not self._stopped.wait(period):
            if self.store.sweep():
                self.metrics.live_sessions.set(len(self.store))
                self._wake_fillers()

    def stop(self, timeout: float = 10.0) -> None:
        self._stopped.set()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout)

    def drain(self, timeout: float) -> bool:
        """Refuse new sessions and new work; wait for queued and in-flight work to finish."""
        self.store.accepting = False
        self.ready.clear()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._cond:
                if not self._queue and self._inflight == 0:
                    return True
            time.sleep(0.01)
        return False

    @property
    def draining(self) -> bool:
        return not self.store.accepting

    # ------------------------------------------------------------------ validation helpers
    def _text(self, raw, field: str, base: int = 0) -> Text:
        """The text's one validation (vldrive.session.check_text), as INVALID_ARGUMENT."""
        try:
            return self.model.check_text(raw, field, self.tokenizer, base)
        except FieldError as e:
            raise ServiceError(Code.INVALID_ARGUMENT, e.message, field=e.field) from None

    def _options(self, frame_window: int | None, stride: int | None) -> tuple[int, int]:
        cfg, st = self.model.cfg, self.settings
        w = frame_window or min(cfg.frame_window, st.max_frame_window)
        s = stride or cfg.lm_frame_stride
        if not 1 <= w <= st.max_frame_window:
            raise invalid("options.frame_window",
                          f"must be between 1 and {st.max_frame_window}, got {w}")
        if not 1 <= s <= st.max_lm_frame_stride:
            raise invalid("options.lm_frame_stride",
                          f"must be between 1 and {st.max_lm_frame_stride}, got {s}")
        return w, s

    def _check_room_locked(self) -> None:
        if self._stop:
            raise ServiceError(Code.UNAVAILABLE, "server: shutting down")
        if len(self._queue) >= self.settings.queue_size:
            self.metrics.rejections.labels("queue_full").inc()
            raise ServiceError(Code.RESOURCE_EXHAUSTED,
                               f"queue: full ({self.settings.queue_size} pending steps)",
                               retry_after_s=max(0.05, self.settings.max_wait_ms / 1000))

    def check_room(self) -> None:
        """The cheap queue check, for a transport to make before it reads and decodes a
        body (the check at submission stays: the queue may fill in between)."""
        with self._cond:
            self._check_room_locked()

    def _submit(self, job) -> Future:
        with self._cond:
            self._check_room_locked()
            job_enq = self.clock()
            if isinstance(job, _StepJob):
                job.enqueued = job_enq
            self._queue.append(job)
            self.metrics.queue_depth.set(len(self._queue))
            # every waiter re-checks: an idle worker takes the job, a worker filling a batch
            # may take it too (or learn that it has to stop waiting)
            self._cond.notify_all()
        return job.future

    # ------------------------------------------------------------------ public API
    def create_session(self, owner: str | None, vehicle_id: str = "",
                       instruction: bytes | str | None = None, frame_window: int | None = None,
                       lm_frame_stride: int | None = None) -> dict:
        if self.draining:
            raise ServiceError(Code.UNAVAILABLE, "server: draining, not accepting new sessions")
        text = (EMPTY_TEXT if instruction in (None, b"", "")
                else self._text(instruction, "instruction"))
        if len(vehicle_id) > 128:
            raise invalid("vehicle_id", f"at most 128 characters, got {len(vehicle_id)}")
        w, s = self._options(frame_window, lm_frame_stride)

        def make(sid: str, now: float) -> Session:
            core = self.model.new_session(w, s, vehicle_id=vehicle_id,
                                          seed=int.from_bytes(sid.encode()[:8], "little"))
            return Session(sid, owner, core, created=now, last_used=now, busy=True)

        try:
            sess = self.store.add(make)
        except ServiceError as e:
            if e.code == Code.RESOURCE_EXHAUSTED:
                self.metrics.rejections.labels("session_limit").inc()
            raise
        self.metrics.live_sessions.set(len(self.store))
        try:
            self._submit(_TextJob(sess, "instruction", text)).result()
            if self.journal is not None:
                # version 0: the snapshot after the first instruction; changes are recorded
                # from here on
                sess.core.pending = []
                self.journal.create(sess.id, owner, sess.core.to_record())
        except BaseException:
            self.store.release(sess)
            self.store.close(sess.id, owner)
            self.metrics.live_sessions.set(len(self.store))
            raise
        self.store.release(sess)
        log.info("session created id=%s vehicle=%r window=%d stride=%d instruction=%r",
                 log_id(sess.id), vehicle_id, w, s, text.text)
        return sess.summary(self.clock())

    # ------------------------------------------------------------------ journal
    def _session(self, session_id: str, owner: str | None, acquire: bool = False) -> Session:
        """The session, from this process or (journal) rebuilt from Redis; acquire=True marks
        it busy (SessionStore.acquire)."""
        if self.journal is None:
            return (self.store.acquire if acquire else self.store.get)(session_id, owner)
        s = self.store.peek(session_id)
        if s is not None and s.busy:
            # an operation on it is in flight here: the store answers (ABORTED for a second
            # operation; a read sees the local copy)
            return (self.store.acquire if acquire else self.store.get)(session_id, owner)
        head = self.journal.version(session_id)
        if head is None or head[1] != owner:
            if s is not None and head is None:
                self.store.discard(s)             # closed or expired on another replica
                self.metrics.live_sessions.set(len(self.store))
            raise _not_found(session_id)
        if s is None or s.version != head[0]:
            if s is not None:
                self.store.discard(s)             # another replica stepped it since
            self._rebuild(session_id, owner)
        else:
            self.store.touch(s)                   # in use fleet-wide: not idle here either
        return (self.store.acquire if acquire else self.store.get)(session_id, owner)

    def _rebuild(self, session_id: str, owner: str | None) -> Session:
        t0 = time.monotonic()
        rec = self.journal.load(session_id)
        if rec is None or rec.owner != owner:
            raise _not_found(session_id)
        try:
            core = DriveSession.from_record(rec.snapshot, device=self._device)
            for d in rec.deltas:
                core.apply_deltas(d)
        except ValueError as e:
            log.error("session journal unreadable id=%s: %s", log_id(session_id), e)
            raise ServiceError(Code.INTERNAL, f"state store: session journal unreadable: "
                                              f"{e}") from None
        core.pending = []
        now = self.clock()
        answers = OrderedDict(sorted((int(k), StepOutcome.from_json(v))
                                     for k, v in rec.answers.items()))
        s = self.store.insert(Session(session_id, rec.owner, core, created=now, last_used=now,
                                      answers=answers, version=rec.version,
                                      snap_version=rec.snap_version))
        self.metrics.live_sessions.set(len(self.store))
        log.info("session rebuilt from the journal id=%s version=%d deltas=%d in %.1f ms",
                 log_id(session_id), rec.version, len(rec.deltas),
                 (time.monotonic() - t0) * 1000)
        return s

    def _journal_item(self, s: Session):
        """What to write for a session's committed change: its deltas, or every
        `snapshot_every` versions a full snapshot (which trims the list); None if nothing
        changed."""
        core = s.core
        if s.version + 1 - s.snap_version >= self.journal.snapshot_every:
            core.take_deltas()
            blob, snap = core.to_record(), True
        else:
            blob, snap = core.take_deltas(), False
            if blob is None:
                return None
        answers = json.dumps({str(k): v.to_json() for k, v in s.answers.items()},
                             separators=(",", ":"))
        return (s.id, s.version, blob, snap, answers)

    def _write_journal(self, sessions: list[Session]) -> list[ServiceError | None]:
        """Journal each session's committed change (one pipeline); per session None, or the
        error to answer with — its copy here is then dropped (the journal does not have what
        it holds), so a retry rebuilds it from the journal."""
        errs: list[ServiceError | None] = [None] * len(sessions)
        todo = [(i, it) for i, s in enumerate(sessions)
                if (it := self._journal_item(s)) is not None]
        if not todo:
            return errs
        try:
            res = self.journal.append([it for _, it in todo])
        except ServiceError as e:
            res = [e] * len(todo)
        for (i, it), rc in zip(todo, res):
            s = sessions[i]
            if isinstance(rc, int) and rc > 0:
                s.version = rc
                if it[3]:
                    s.snap_version = rc
                continue
            self.store.discard(s)
            if rc == self.journal.GONE:
                errs[i] = _not_found(s.id)
            elif isinstance(rc, ServiceError):
                errs[i] = rc
            else:
                log.warning("journal write refused id=%s: %s", log_id(s.id),
                            "version moved on (another replica)" if rc == self.journal.MOVED
                            else rc)
                errs[i] = ServiceError(Code.UNAVAILABLE, "state store: the session changed on "
                                       "another replica; retry", retry_after_s=0.05)
        return errs

    # ------------------------------------------------------------------ public API (cont.)
    def get_session(self, session_id: str, owner: str | None) -> dict:
        return self._session(session_id, owner).summary(self.clock())

    def close_session(self, session_id: str, owner: str | None) -> dict:
        if self.journal is None:
            s = self.store.close(session_id, owner)
            frames = s.core.frames_seen
        else:
            head = self.journal.version(session_id)
            if head is None or head[1] != owner:
                raise _not_found(session_id)
            s = self.store.peek(session_id)
            if s is not None and s.busy:
                raise ServiceError(Code.ABORTED,
                                   "session_id: a request for this session is in flight")
            if s is not None:
                s.closed = True
                self.store.discard(s)
            self.journal.close(session_id)            # gone for every replica
            frames = s.core.frames_seen if s is not None else -1
        self.metrics.live_sessions.set(len(self.store))
        self._wake_fillers()
        log.info("session closed id=%s frames=%d", log_id(session_id), frames)
        return {"session_id": session_id, "closed": True}

    def _text_op(self, session_id: str, owner: str | None, kind: str, raw) -> dict:
        sess = self._session(session_id, owner, acquire=True)
        try:
            base = sess.core.text_length if kind == "notice" else 0
            text = self._text(raw, kind, base)
            self._submit(_TextJob(sess, kind, text)).result()
            if self.journal is not None:
                err = self._write_journal([sess])[0]
                if err is not None:
                    raise err
        finally:
            self.store.release(sess)
        log.info("session %s id=%s text=%r", kind, log_id(sess.id), text.text)
        return sess.summary(self.clock())

    def set_instruction(self, session_id: str, owner: str | None, instruction) -> dict:
        return self._text_op(session_id, owner, "instruction", instruction)

    def add_notice(self, session_id: str, owner: str | None, notice) -> dict:
        return self._text_op(session_id, owner, "notice", notice)

    def step(self, session_id: str, owner: str | None, inp: StepInput) -> Future:
        """Validate and enqueue one frame; the future resolves to a StepOutcome (or raises a
        ServiceError). Every rejection here happens before the session is touched."""
        received = self.clock()
        sess = self._session(session_id, owner, acquire=True)
        try:
            core = sess.core
            if inp.frame_index <= core.last_frame_index:
                prev = sess.answers.get(inp.frame_index)
                if prev is not None:
                    # a retry of a step already applied: its answer again, nothing re-run
                    self.store.release(sess)
                    done: Future = Future()
                    done.set_result(prev)
                    return done
                raise ServiceError(Code.FAILED_PRECONDITION,
                                   f"frame_index: {inp.frame_index} is not greater than the last "
                                   f"frame index {core.last_frame_index}", field="frame_index")
            instr = (None if inp.instruction is None
                     else self._text(inp.instruction, "instruction"))
            # the frame's notice follows its instruction, else the session's text
            base = len(instr.ids) if instr else core.text_length
            notice = None if inp.notice is None else self._text(inp.notice, "notice", base)
            seed = (core.seed * 1_000_003 + inp.frame_index) & 0xFFFFFFFF
            try:
                frame = self.codec.decode(inp.frame, seed=seed)
            except FieldError as e:
                raise ServiceError(Code.INVALID_ARGUMENT, e.message, field=e.field) from None
            deadline_ms = inp.deadline_ms if inp.deadline_ms > 0 else self.settings.deadline_ms
            job = _StepJob(sess, frame, float(inp.frame.speed), inp.frame_index, instr, notice,
                           received, received + deadline_ms / 1000.0,
                           front=inp.frame.cameras.get("front"))
            fut = self._submit(job)
        except BaseException:
            self.store.release(sess)
            raise
        fut.add_done_callback(lambda _f: self.store.release(sess))
        return fut

    # ------------------------------------------------------------------ worker
    def _run(self, worker: int = 0) -> None:
        # Each worker thread sets its own intra-op thread count: every thread that runs a
        # parallel torch op gets an OpenMP team of its own (see ServerSettings.workers).
        torch.set_num_threads(self.settings.resolved_threads())
        try:
            if self.settings.warmup:
                self._warmup()
        except Exception:
            log.exception("warm-up failed")
        try:
            self._warm.wait(timeout=600)
        except threading.BrokenBarrierError:
            pass
        if worker == 0:
            self.ready.set()
            log.info("engine ready: %s dtype=%s workers=%d threads=%d max_batch=%d "
                     "OMP_WAIT_POLICY=%s", self.model.cfg.name, self.model.dtype,
                     self.settings.resolved_workers(), torch.get_num_threads(),
                     self.settings.max_batch, os.environ.get("OMP_WAIT_POLICY", "(unset)"))
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if self._stop and not self._queue:
                    return
                first = self._queue.popleft()
                self._inflight += 1
                # a worker filling a batch stops waiting once every session is in flight
                self._cond.notify_all()
            taken = 1
            try:
                if isinstance(first, _TextJob):
                    self._run_text(first)
                    continue
                batch = [first]
                # the fill wait never outlasts a held frame's deadline: a frame held for
                # company must still start in time (max_wait_ms may exceed deadline_ms)
                end = min(time.monotonic() + self.settings.max_wait_ms / 1000.0,
                          self._start_by(first))
                # waiting for more work only pays if another live session could still send
                # a frame; a lone vehicle never waits for a batch to fill. With several
                # workers, sessions stepping on another worker cannot join this batch.
                limit = min(self.settings.max_batch, max(1, len(self.store)))
                with self._cond:
                    while len(batch) < limit:
                        if self._queue:
                            if isinstance(self._queue[0], _TextJob):
                                break             # keep queue order: text ops run next
                            batch.append(self._queue.popleft())
                            end = min(end, self._start_by(batch[-1]))
                            self._inflight += 1
                            taken += 1
                            continue
                        left = end - time.monotonic()
                        if left <= 0 or self._stop or self._inflight >= len(self.store):
                            break
                        self._cond.wait(left)
                    self.metrics.queue_depth.set(len(self._queue))
                self.worker_batches[worker] += 1
                self._run_batch(batch)
            finally:
                with self._cond:
                    self._inflight -= taken
                    self._cond.notify_all()

    def _start_by(self, job) -> float:
        """The time.monotonic() by which a held job's batch must start: its deadline (on the
        engine's clock) less a margin for taking the lock and building the batch."""
        if not isinstance(job, _StepJob):
            return float("inf")
        return time.monotonic() + (job.deadline - self.clock()) - _START_MARGIN_S

    def _wake_fillers(self) -> None:
        """The live-session count shrank: a worker waiting for a closed or expired session's
        frame must re-check and stop waiting."""
        with self._cond:
            self._cond.notify_all()

    def _warmup(self) -> None:
        with torch.inference_mode():
            x = synthetic_sensors(self.model.cfg.encoder, 1, speed=1.0, points=1000)
            for _ in range(2):
                st = self.model.new_session()
                self.model.set_instruction(st, self.tokenizer.encode("Follow the road."))
                self.model.step([st], self.model.encode(x))

    def _run_text(self, job: _TextJob) -> None:
        try:
            with torch.inference_mode():
                core = job.session.core
                if job.kind == "instruction":
                    self.model.set_instruction(core, job.text)
                else:
                    self.model.add_notice(core, job.text)
            job.future.set_result(None)
        except Exception as e:       # a bug, not bad input: inputs were validated
            log.exception("text job failed")
            job.future.set_exception(ServiceError(Code.INTERNAL, f"internal error: {e}"))

    def _run_batch(self, jobs: list[_StepJob]) -> None:
        start = self.clock()
        live = []
        for j in jobs:
            if start > j.deadline:
                waited = (start - j.received) * 1000
                self.metrics.rejections.labels("deadline").inc()
                j.future.set_exception(ServiceError(
                    Code.DEADLINE_EXCEEDED,
                    f"deadline_ms: step could not start before its deadline "
                    f"(waited {waited:.0f} ms)", field="deadline_ms"))
            else:
                live.append(j)
        if not live:
            return
        try:
            with torch.inference_mode():
                feats = self.model.encode(self.codec.collate([j.frame for j in live]))
                # each frame's text and the controller go into the step: a session commits
                # all of it, or (its step failed) nothing
                results = self.model.step([j.session.core for j in live], feats,
                                          instructions=[j.instruction for j in live],
                                          notices=[j.notice for j in live],
                                          speeds=[j.speed for j in live],
                                          frame_indices=[j.frame_index for j in live])
        except Exception as e:
            log.exception("batch failed")
            for j in live:
                j.future.set_exception(ServiceError(Code.INTERNAL, f"internal error: {e}"))
            return
        done = self.clock()
        model_ms = (done - start) * 1000
        self.metrics.batch_size.observe(len(live))
        self.metrics.model_ms.observe(model_ms)
        answered: list[tuple[_StepJob, StepOutcome]] = []
        for j, r in zip(live, results):
            s = j.session
            if not r.ok:              # nothing of this frame was committed; batch-mates were
                self.metrics.rejections.labels("non_finite").inc()
                j.future.set_exception(ServiceError(
                    Code.INTERNAL, "waypoints: the model's output for this frame is not finite; "
                                   "the session is unchanged", field="waypoints"))
                continue
            c = r.control
            queue_ms = (start - j.enqueued) * 1000
            total_ms = (done - j.received) * 1000
            self.metrics.queue_ms.observe(queue_ms)
            self.metrics.total_ms.observe(total_ms)
            out = StepOutcome(
                s.id, j.frame_index, [(float(x), float(y)) for x, y in r.waypoints.tolist()],
                float(c.steer), float(c.throttle), bool(c.brake), r.end_prob, r.end_fired,
                r.kept_tokens, r.committed, len(live), round(queue_ms, 3), round(model_ms, 3),
                round(total_ms, 3))
            log.debug("step session=%s frame=%d kept=%d steer=%.3f throttle=%.3f brake=%d "
                      "batch=%d queue_ms=%.1f model_ms=%.1f", log_id(s.id), j.frame_index,
                      r.kept_tokens, c.steer, c.throttle, c.brake, len(live), queue_ms, model_ms)
            s.answers[j.frame_index] = out
            while len(s.answers) > KEEP_ANSWERS:
                s.answers.popitem(last=False)
            answered.append((j, out))
        # the journal has each change before its answer goes out
        errs = (self._write_journal([j.session for j, _ in answered]) if self.journal
                else [None] * len(answered))
        for (j, out), err in zip(answered, errs):
            if err is None:
                j.future.set_result(out)
                for observe in self.observers:
                    try:
                        observe(j.session, j.front, out)
                    except Exception:            # a watcher's bug never fails a step
                        log.exception("step observer failed")
            else:
                j.future.set_exception(err)


def model_info(engine: Engine) -> dict:
    """What GET /v1/model and GetModel publish: preset, sensor spec, limits."""
    from vldrive.config import sensor_spec

    m, s = engine.model, engine.settings
    return {
        "preset": m.cfg.name,
        "dtype": "bf16" if m.dtype == torch.bfloat16 else "fp32",
        # the checkpoint's name, not the server's filesystem path
        "checkpoint": os.path.basename(os.path.normpath(s.checkpoint)) if s.checkpoint else None,
        "parameters": sum(p.numel() for p in m.parameters()),
        "sensor_spec": sensor_spec(m.cfg),
        "limits": {
            "max_sessions": s.max_sessions, "session_ttl_s": s.session_ttl_s,
            "max_batch": s.max_batch, "queue_size": s.queue_size,
            "default_deadline_ms": s.deadline_ms, "max_body_bytes": s.max_body_bytes,
            "max_frame_window": s.max_frame_window, "max_lm_frame_stride": s.max_lm_frame_stride,
            "max_text_tokens": m.cfg.lm.max_text_tokens,
            "default_frame_window": min(m.cfg.frame_window, s.max_frame_window),
            "default_lm_frame_stride": m.cfg.lm_frame_stride,
            "end_threshold": m.cfg.end_threshold,
        },
    }
