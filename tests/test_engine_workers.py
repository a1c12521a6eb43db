"""Several engine workers: same answers as one, real concurrency, no needless batch waits."""
from __future__ import annotations

import threading

import numpy as np

from service_helpers import make_engine, step_input


def _drive(eng, n_sessions: int, n_frames: int, concurrent: bool) -> dict:
    sids = [eng.create_session(None, instruction="Turn left at the next intersection.")
            ["session_id"] for _ in range(n_sessions)]
    out = {i: [] for i in range(n_sessions)}

    def run(i: int) -> None:
        for t in range(n_frames):
            r = eng.step(sids[i], None, step_input(t + 7 * i)).result(timeout=60)
            out[i].append((r.waypoints, r.steer, r.throttle, r.end_probability, r.batch_size))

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


def test_two_workers_answer_as_one_worker_alone():
    alone = make_engine(workers=1, max_batch=1)
    multi = make_engine(workers=2, threads=1, max_batch=4, max_wait_ms=20.0)
    try:
        ref = _drive(alone, 5, 6, concurrent=False)
        got = _drive(multi, 5, 6, concurrent=True)
        for i in ref:
            for (wa, sa, ta, pa, _), (wb, sb, tb, pb, _) in zip(ref[i], got[i]):
                np.testing.assert_allclose(np.asarray(wb), np.asarray(wa), atol=1e-4, rtol=0)
                assert abs(sa - sb) < 1e-4 and abs(ta - tb) < 1e-4 and abs(pa - pb) < 1e-4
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
    eng = make_engine(workers=2, threads=1, max_batch=8, max_wait_ms=5000.0)
    try:
        got = _drive(eng, 2, 3, concurrent=True)
        assert len(got[0]) == len(got[1]) == 3
        assert eng.metrics.queue_ms._sum.get() / 6 < 2500      # never the full 5 s wait
    finally:
        eng.stop()


def test_idle_sessions_expire_without_further_requests():
    import time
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
