"""The engine (service/engine.py): batching, workers, expiry, and what a step that fails does.

A frame whose model output is not finite fails alone: its session is left exactly as it was
(text included), and the sessions batched with it commit as if it had not been there. A batch
whose step raises fails as a whole and leaves every session in it bit-identical. Several
workers answer as one; a batch stops waiting once every session is in; idle sessions expire.
Text is validated once, before the session is touched (the budget counts the session's text).
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from model_helpers import assert_same, snapshot
from service_helpers import make_engine, step_input
from wire.errors import ServiceError

POISON_SPEED = 7.25          # the frame whose encoder features are made NaN


def _poison(eng) -> None:
    encode = eng.model.encode

    def poisoned(x):
        f = encode(x)
        bad = (x["velocity"].reshape(-1) == POISON_SPEED)
        return torch.where(bad[:, None, None], torch.full_like(f, float("nan")), f)
    eng.model.encode = poisoned


def _key(r):
    return np.asarray(r.waypoints), r.steer, r.throttle, r.end_probability


def _summary(eng, sid):
    s = eng.get_session(sid, None)
    return {k: v for k, v in s.items() if k not in ("age_s", "idle_s")}


@pytest.mark.parametrize("text", [{"notice": "Watch the cyclist."},
                                  {"instruction": "Turn right.", "notice": "Mind the bus."}])
def test_non_finite_frame_fails_alone_and_changes_nothing(text):
    eng = make_engine(max_batch=8, max_wait_ms=500.0, deadline_ms=10000.0)
    ref = make_engine(max_batch=1)
    try:
        _poison(eng)
        instr = "Turn left at the next intersection."
        sids = [eng.create_session(None, instruction=instr)["session_id"] for _ in range(3)]
        rsids = [ref.create_session(None, instruction=instr)["session_id"] for _ in range(3)]
        for t in range(2):
            for i in range(3):
                eng.step(sids[i], None, step_input(t + 10 * i)).result(60)
                ref.step(rsids[i], None, step_input(t + 10 * i)).result(60)
        before = _summary(eng, sids[0])
        core = snapshot(eng.store.get(sids[0], None).core)
        # frame 2 of all three in one batch: session 0's is poisoned and carries text
        futs = {}

        def go(i):
            kw = {"speed": POISON_SPEED, **text} if i == 0 else {}
            futs[i] = eng.step(sids[i], None, step_input(2 + 10 * i, **kw))
        ths = [threading.Thread(target=go, args=(i,)) for i in range(3)]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
        with pytest.raises(ServiceError) as e:
            futs[0].result(60)
        assert e.value.code.name == "INTERNAL"
        assert str(e.value).startswith("waypoints: the model's output for this frame is not "
                                       "finite; the session is unchanged")
        assert _summary(eng, sids[0]) == before          # no frame, no text, same caches
        assert_same(snapshot(eng.store.get(sids[0], None).core), core)
        for i in (1, 2):                                 # batch-mates: as if stepped alone
            got = futs[i].result(60)
            assert got.batch_size == 3
            want = ref.step(rsids[i], None, step_input(2 + 10 * i)).result(60)
            for a, b in zip(_key(got), _key(want)):
                np.testing.assert_allclose(a, b, atol=1e-4, rtol=0)
        # the poisoned session's next good frame = a session that never saw the bad one
        got = eng.step(sids[0], None, step_input(2)).result(60)
        want = ref.step(rsids[0], None, step_input(2)).result(60)
        for a, b in zip(_key(got), _key(want)):
            np.testing.assert_allclose(a, b, atol=1e-4, rtol=0)
        assert 'vldrive_rejections_total{reason="non_finite"} 1.0' in eng.metrics.render().decode()
    finally:
        eng.stop()
        ref.stop()


def _drive(eng, n_sessions: int, n_frames: int, concurrent: bool, close: bool = False) -> dict:
    sids = [eng.create_session(None, instruction="Turn left at the next intersection.")
            ["session_id"] for _ in range(n_sessions)]
    out = {i: [] for i in range(n_sessions)}

    def run(i: int) -> None:
        for t in range(n_frames):
            r = eng.step(sids[i], None, step_input(t + 7 * i)).result(timeout=60)
            out[i].append((r.waypoints, r.steer, r.throttle, r.end_probability, r.batch_size))
        if close:                  # a vehicle that is done leaves, as a real client does
            eng.close_session(sids[i], None)

    if concurrent:
        ths = [threading.Thread(target=run, args=(i,)) for i in range(n_sessions)]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
    else:
        for i in range(n_sessions):
            run(i)
    return out


def _assert_same_answers(ref: dict, got: dict) -> None:
    """Every session's answers (waypoints, steer, throttle, end probability) in ``got`` equal
    ``ref``'s, frame by frame (both from ``_drive``)."""
    for i in ref:
        for (wa, sa, ta, pa, _), (wb, sb, tb, pb, _) in zip(ref[i], got[i]):
            np.testing.assert_allclose(np.asarray(wb), np.asarray(wa), atol=1e-4, rtol=0)
            assert abs(sa - sb) < 1e-4 and abs(ta - tb) < 1e-4 and abs(pa - pb) < 1e-4


def test_two_workers_answer_as_one_worker_alone():
    alone = make_engine(workers=1, max_batch=1)
    multi = make_engine(workers=2, threads=1, max_batch=4, max_wait_ms=20.0)
    try:
        ref = _drive(alone, 5, 6, concurrent=False)
        got = _drive(multi, 5, 6, concurrent=True)
        _assert_same_answers(ref, got)
        # both workers really ran batches, and some batches held several sessions
        assert all(n > 0 for n in multi.worker_batches), multi.worker_batches
        assert max(b for i in got for *_, b in got[i]) > 1
    finally:
        alone.stop()
        multi.stop()


def test_batch_stops_waiting_once_every_session_is_in():
    # two live sessions, two workers, a 5 s batch-fill wait: a worker holding one session's
    # frame while the other session's frame runs on the other worker must not wait for a
    # frame that cannot come
    # frame that cannot come. The sessions close when done: a session that finishes first
    # is gone, so the other's last frame must not wait for it either.
    eng = make_engine(workers=2, threads=1, max_batch=8, max_wait_ms=5000.0,
                      deadline_ms=30000.0)
    try:
        got = _drive(eng, 2, 3, concurrent=True, close=True)
        assert len(got[0]) == len(got[1]) == 3
        assert eng.metrics.queue_ms._sum.get() / 6 < 2500      # never the full 5 s wait
    finally:
        eng.stop()


def _sessions(eng, n: int) -> list[str]:
    return [eng.create_session(None, instruction="Follow the road.")["session_id"]
            for _ in range(n)]


def test_batch_fill_wait_never_outlasts_a_held_frames_deadline():
    # two live sessions, one of them idle; the fill wait (5 s) is longer than the step's
    # deadline (0.6 s): the held frame must start in time, never be dropped for the wait
    eng = make_engine(workers=1, max_batch=8, max_wait_ms=5000.0, deadline_ms=600.0)
    try:
        sids = _sessions(eng, 2)
        for t in range(2):
            r = eng.step(sids[0], None, step_input(t)).result(timeout=30)
            assert r.batch_size == 1
        assert eng.get_session(sids[0], None)["frames_seen"] == 2
        assert eng.metrics.rejections.labels("deadline")._value.get() == 0
    finally:
        eng.stop()


def test_closing_a_session_ends_a_wait_for_its_frame():
    # one worker holds session 0's frame waiting (5 s) for session 1's; session 1 closes
    # instead: the wait ends then, not after the full 5 s (a liveness bound, not a timing)
    eng = make_engine(workers=1, max_batch=8, max_wait_ms=5000.0, deadline_ms=30000.0)
    try:
        sids = _sessions(eng, 2)
        fut = eng.step(sids[0], None, step_input(0))
        time.sleep(0.2)
        assert not fut.done()                       # it is waiting for company
        eng.close_session(sids[1], None)
        r = fut.result(timeout=30)
        assert r.batch_size == 1
        assert eng.metrics.queue_ms._sum.get() < 4.0 * 1000
    finally:
        eng.stop()


def test_idle_sessions_expire_without_further_requests():
    eng = make_engine(session_ttl_s=0.3)
    try:
        for _ in range(2):
            eng.create_session(None, instruction="Follow the road.")
        assert len(eng.store) == 2
        for _ in range(60):                      # bounded: ≤ 3 s
            if len(eng.store) == 0:
                break
            time.sleep(0.05)
        assert len(eng.store) == 0
        assert "vldrive_live_sessions 0.0" in eng.metrics.render().decode()
    finally:
        eng.stop()


def test_failed_batch_fails_whole_and_changes_no_session():
    """An exception inside the model's step (here a fault injected into the LM) fails every
    frame of the batch and leaves every session in it bit-identical, also the ones whose
    frame carried an instruction or a notice; the sessions then go on as if it never ran."""
    eng = make_engine(max_batch=8, max_wait_ms=500.0, deadline_ms=10000.0)
    ref = make_engine(max_batch=1)
    try:
        instr = "Turn left at the next intersection."
        sids = [eng.create_session(None, instruction=instr)["session_id"] for _ in range(3)]
        rsids = [ref.create_session(None, instruction=instr)["session_id"] for _ in range(3)]
        for i in range(3):
            eng.step(sids[i], None, step_input(10 * i)).result(60)
            ref.step(rsids[i], None, step_input(10 * i)).result(60)
        before = [snapshot(eng.store.get(s, None).core) for s in sids]
        summaries = [_summary(eng, s) for s in sids]
        texts = [{"instruction": "Turn right.", "notice": "Mind the bus."},
                 {"notice": "Watch the cyclist."}, {}]
        lm = eng.model.lm

        def fault(*args, **kwargs):
            raise RuntimeError("simulated device fault")
        lm.step_visual = fault                       # an instance attribute: every call fails
        futs = {}

        def go(i):
            futs[i] = eng.step(sids[i], None, step_input(1 + 10 * i, **texts[i]))
        ths = [threading.Thread(target=go, args=(i,)) for i in range(3)]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
        for i in range(3):
            with pytest.raises(ServiceError) as e:
                futs[i].result(60)
            assert e.value.code.name == "INTERNAL"
            assert str(e.value) == "internal error: simulated device fault"
        del lm.step_visual
        for i, s in enumerate(sids):
            assert_same(snapshot(eng.store.get(s, None).core), before[i], f"session[{i}]")
            assert _summary(eng, s) == summaries[i]
        for i in range(3):                           # the same frames again, now working
            got = eng.step(sids[i], None, step_input(1 + 10 * i, **texts[i])).result(60)
            want = ref.step(rsids[i], None, step_input(1 + 10 * i, **texts[i])).result(60)
            for a, b in zip(_key(got), _key(want)):
                np.testing.assert_allclose(a, b, atol=1e-4, rtol=0)
            assert _summary(eng, sids[i])["notices"] == _summary(ref, rsids[i])["notices"]
    finally:
        eng.stop()
        ref.stop()


def test_text_validated_once_budget_counts_the_session_text():
    eng = make_engine()
    try:
        tok, limit = eng.tokenizer, eng.model.cfg.lm.max_text_tokens
        long_instr = "Turn left at the next intersection, then keep right. " * 7
        notice = "Watch the cyclist on the right and slow down now. " * 4
        ni, nn = len(tok.encode(long_instr)), len(tok.encode(notice))
        assert ni <= limit and nn <= limit < ni + nn
        sid = eng.create_session(None, instruction=long_instr)["session_id"]
        before = _summary(eng, sid)
        want = (f"notice: {ni + nn} text tokens exceed the limit of {limit} "
                f"({ni} already in this session)")
        for call in (lambda: eng.add_notice(sid, None, notice),
                     lambda: eng.step(sid, None, step_input(0, notice=notice))):
            with pytest.raises(ServiceError) as e:
                call()
            assert e.value.code.name == "INVALID_ARGUMENT" and e.value.field == "notice"
            assert str(e.value) == want
        with pytest.raises(ServiceError) as e:       # the tokenizer's checks, field named
            eng.step(sid, None, step_input(0, instruction="   "))
        assert (e.value.field, str(e.value)) == ("instruction", "instruction: must not be empty")
        assert _summary(eng, sid) == before          # nothing reached the session
        # with a short instruction in the same frame, the notice fits: the budget counts it
        eng.step(sid, None, step_input(0, instruction="Stop.", notice=notice)).result(60)
        s = _summary(eng, sid)
        assert (s["instruction"], s["notices"], s["frames_seen"]) == ("Stop.", [notice], 1)
        assert s["cached_tokens"] >= len(tok.encode("Stop.")) + nn
    finally:
        eng.stop()


def test_a_causal_model_serves_through_the_engine_batched_as_alone():
    """The w/o-DDIA ablation (plain causal attention, its window's sequence run again each
    step) behind the real engine: batched sessions answer as each alone, and the session's
    summary counts the LM frames it keeps."""
    from vldrive.config import ablate
    alone = make_engine(max_batch=1)
    multi = make_engine(max_batch=4, max_wait_ms=50.0)
    try:
        for e in (alone, multi):
            ablate(e.model.cfg, "ddia")
        ref = _drive(alone, 3, 5, concurrent=False)
        got = _drive(multi, 3, 5, concurrent=True)
        _assert_same_answers(ref, got)
        assert max(b for i in got for *_, b in got[i]) > 1
        sid = multi.create_session(None, instruction="Follow the road.")["session_id"]
        for t in range(5):
            multi.step(sid, None, step_input(t)).result(timeout=60)
        s = multi.get_session(sid, None)
        assert s["frames_seen"] == 5 and s["cached_frames"] == 3       # stride 2: 0, 2, 4
    finally:
        alone.stop()
        multi.stop()
