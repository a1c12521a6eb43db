"""The rewritten cached path: ring-buffer caches, one batched attention per layer.

(a) a 60-frame stride-2 stream (window filling, evicting, the ring wrapping, notices at a
    stride and a non-stride frame) equals the full forward (forward_clip) ≤ 1e-4 fp32;
(b) sessions at different cache lengths, stride phases, windows and strides, with an
    instruction change and notices applied to some of them mid-run, batched = alone;
plus layer-group loading. Texts reach the model between frames or with their frame (`via`),
both ways equal. The caches alone: tests/test_kv_cache.py; the session object (clone, a failed
step): tests/test_session.py.
"""
import pytest
import torch

from model_helpers import decisive_model

from vldrive import kv_cache

TOL = 1e-4
INSTR = [5, 17, 33, 2, 9, 41]
NOTICES = {13: [7, 8, 99], 36: [120, 3]}


@pytest.fixture(scope="module")
def model():
    return decisive_model()


def feats_for(model, T, seed):
    e = model.cfg.encoder
    return torch.randn(1, T, e.n_tokens, e.d_model, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("via", ["between", "step"])
def test_stride2_stream_with_notices_and_eviction_equals_full(model, via):
    T, window, stride = 60, 6, 2
    feats = feats_for(model, T, seed=21)
    st = model.new_session(frame_window=window, lm_frame_stride=stride)
    model.set_instruction(st, INSTR)
    outs, wrapped = [], False
    for t in range(T):
        notice = NOTICES.get(t)
        if notice is not None and via == "between":
            model.add_notice(st, notice)
            notice = None
        outs.append(model.step([st], feats[:, t], clear_on_end=False, notices=[notice])[0])
        wrapped |= st.vis.start + st.vis.n_tokens > st.vis.capacity
    assert wrapped, "the ring buffer should have wrapped around"
    assert st.vis.n_frames == window - 1 and sum(o.evicted_frames for o in outs) > 0
    texts = [[(0, INSTR)] + sorted(NOTICES.items())]
    no_notice = None
    for t, o in enumerate(outs):
        assert o.committed == (t % stride == 0)
        lm_frames = torch.tensor([[(f % stride == 0 and f < t) or f == t for f in range(T)]])
        with torch.no_grad():
            full = model.forward_clip(feats, texts, lm_frames=lm_frames, window=window,
                                      sample=False)
            if t == T - 1:
                no_notice = model.forward_clip(feats, [[(0, INSTR)]], lm_frames=lm_frames,
                                               window=window, sample=False)
        assert (o.waypoints - full.waypoints[0, t]).abs().max().item() <= TOL, t
        assert (o.end_logits - full.end_logits[0, t]).abs().max().item() <= TOL, t
        assert o.kept_tokens == int(full.keep[0, t].sum())
    # the notices matter (else the check above would not see them)
    assert (outs[-1].waypoints - no_notice.waypoints[0, -1]).abs().max().item() > 10 * TOL


def _preroll(model, seed, frames, window, stride, instr):
    st = model.new_session(frame_window=window, lm_frame_stride=stride)
    model.set_instruction(st, instr)
    f = feats_for(model, frames, seed)
    for t in range(frames):
        model.step([st], f[:, t], clear_on_end=False)
    return st


# per session: (preroll frames, window, stride, instruction)
SESSIONS = [(0, 40, 2, INSTR), (3, 40, 2, [3, 4]), (8, 5, 2, list(range(60, 69))),
            (13, 4, 1, [11, 12, 13, 14]), (6, 3, 3, [200])]
# joint step → [(session, "instruction" | "notice", ids)], applied before that step
EVENTS = {1: [(1, "instruction", [90, 91, 92]), (3, "notice", [7, 8, 99])],
          3: [(0, "notice", [44, 45, 46, 47]), (4, "notice", [1])],
          4: [(2, "instruction", [17])]}


def _apply(model, st, kind, ids):
    (model.set_instruction if kind == "instruction" else model.add_notice)(st, ids)


def _step(model, states, feats, events, via):
    """One joint step; events [(b, kind, ids)] applied before it (between frames) or passed
    with the frame."""
    pending = {"instruction": [None] * len(states), "notice": [None] * len(states)}
    for b, kind, ids in events:
        if via == "between":
            _apply(model, states[b], kind, ids)
        else:
            pending[kind][b] = ids
    return model.step(states, feats, clear_on_end=False, instructions=pending["instruction"],
                      notices=pending["notice"])


@pytest.mark.parametrize("via", ["between", "step"])
@pytest.mark.parametrize("group_bytes", [64 << 20, 1])     # all layers at once / one by one
def test_batched_equals_alone_ragged_phases_and_events(model, monkeypatch, group_bytes, via):
    monkeypatch.setattr(kv_cache.StepKV.__init__, "__defaults__", (group_bytes,))
    K = 7
    states = [_preroll(model, 100 + i, *s) for i, s in enumerate(SESSIONS)]
    alone_states = [s.clone() for s in states]
    # the batch really is ragged: cache lengths and stride phases differ
    assert len({s.vis.n_tokens for s in states}) >= 4
    assert len({s.commits_next for s in states}) == 2
    feats = [feats_for(model, K, seed=500 + i) for i in range(len(states))]
    together = []
    for t in range(K):
        batch = torch.cat([f[:, t] for f in feats], dim=0)
        together.append(_step(model, states, batch, EVENTS.get(t, []), via))
    for b, st in enumerate(alone_states):
        for t in range(K):
            mine = [(0, kind, ids) for bb, kind, ids in EVENTS.get(t, []) if bb == b]
            a = _step(model, [st], feats[b][:, t], mine, via)[0]
            g = together[t][b]
            assert (a.kept_tokens, a.committed, a.evicted_frames) == \
                (g.kept_tokens, g.committed, g.evicted_frames), (b, t)
            assert (a.waypoints - g.waypoints).abs().max().item() <= 1e-5, (b, t)
            assert (a.end_logits - g.end_logits).abs().max().item() <= 1e-5, (b, t)
        s = states[b]
        assert (st.vis.n_tokens, st.vis.n_frames, st.vis.next_pos, st.text.length) == \
            (s.vis.n_tokens, s.vis.n_frames, s.vis.next_pos, s.text.length)
    assert max(len({r.kept_tokens for r in step}) for step in together) > 1
