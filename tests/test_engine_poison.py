"""A frame whose model output is not finite fails alone: its session is left exactly as it
was (text included), and the sessions batched with it commit as if it had not been there."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from wire.errors import ServiceError
from service_helpers import make_engine, step_input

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


def test_non_finite_frame_fails_alone_and_changes_nothing():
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
        # frame 2 of all three in one batch: session 0's is poisoned and carries a notice
        futs = {}

        def go(i):
            kw = {"speed": POISON_SPEED, "notice": "Watch the cyclist."} if i == 0 else {}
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
        assert _summary(eng, sids[0]) == before          # no frame, no notice, same caches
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
