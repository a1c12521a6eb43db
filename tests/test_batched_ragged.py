"""The rewritten cached path: ring-buffer caches, one batched attention per layer.

(a) a 60-frame stride-2 stream (window filling, evicting, the ring wrapping, notices at a
    stride and a non-stride frame) equals the full forward (forward_clip) ≤ 1e-4 fp32;
(b) sessions at different cache lengths, stride phases, windows and strides, with an
    instruction change and notices applied to some of them mid-run, batched = alone;
plus the ring buffer itself, layer-group loading, and clone independence.
"""
import pytest
import torch

from vldrive import kv_cache
from vldrive.config import VLDriveConfig
from vldrive.kv_cache import VisualKV
from vldrive.model import VLDrive

TOL = 1e-4
INSTR = [5, 17, 33, 2, 9, 41]
NOTICES = {13: [7, 8, 99], 36: [120, 3]}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    cfg = VLDriveConfig.from_name("vldrive-tiny")
    m = VLDrive(cfg).eval()
    with torch.no_grad():      # a decisive scorer: kept counts vary from frame to frame
        for lin in [*m.scorer.local_mlp, *m.scorer.score_mlp]:
            if isinstance(lin, torch.nn.Linear):
                lin.weight.normal_(0.0, 2.0 / lin.in_features ** 0.5)
                lin.bias.zero_()
        e = cfg.encoder
        lp = m.scorer(torch.randn(64, e.n_tokens, e.d_model,
                                  generator=torch.Generator().manual_seed(0)))
        m.scorer.score_mlp[-1].bias[1] -= (lp[..., 1] - lp[..., 0]).quantile(0.7)
    return m


def feats_for(model, T, seed):
    e = model.cfg.encoder
    return torch.randn(1, T, e.n_tokens, e.d_model, generator=torch.Generator().manual_seed(seed))


def test_stride2_stream_with_notices_and_eviction_equals_full(model):
    T, window, stride = 60, 6, 2
    feats = feats_for(model, T, seed=21)
    st = model.new_state(frame_window=window, lm_frame_stride=stride)
    model.set_instruction(st, INSTR)
    outs, wrapped = [], False
    for t in range(T):
        if t in NOTICES:
            model.add_notice(st, NOTICES[t])
        outs.append(model.step([st], feats[:, t], clear_on_end=False)[0])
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
    st = model.new_state(frame_window=window, lm_frame_stride=stride)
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


@pytest.mark.parametrize("group_bytes", [64 << 20, 1])     # all layers at once / one by one
def test_batched_equals_alone_ragged_phases_and_events(model, monkeypatch, group_bytes):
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
        for b, kind, ids in EVENTS.get(t, []):
            _apply(model, states[b], kind, ids)
        batch = torch.cat([f[:, t] for f in feats], dim=0)
        together.append(model.step(states, batch, clear_on_end=False))
    for b, st in enumerate(alone_states):
        for t in range(K):
            for bb, kind, ids in EVENTS.get(t, []):
                if bb == b:
                    _apply(model, st, kind, ids)
            a = model.step([st], feats[b][:, t], clear_on_end=False)[0]
            g = together[t][b]
            assert (a.kept_tokens, a.committed, a.evicted_frames) == \
                (g.kept_tokens, g.committed, g.evicted_frames), (b, t)
            assert (a.waypoints - g.waypoints).abs().max().item() <= 1e-5, (b, t)
            assert (a.end_logits - g.end_logits).abs().max().item() <= 1e-5, (b, t)
        s = states[b]
        assert (st.vis.n_tokens, st.vis.n_frames, st.vis.next_pos, st.text.length) == \
            (s.vis.n_tokens, s.vis.n_frames, s.vis.next_pos, s.text.length)
    assert max(len({r.kept_tokens for r in step}) for step in together) > 1


def test_ring_buffer_keeps_the_newest_frames():
    vis = VisualKV(n_layers=2, max_frames=3, tokens_per_frame=4)
    frames = []
    for i, n in enumerate([4, 1, 3, 4, 2, 4, 4, 1]):
        new = torch.full((2, 2, 1, n, 2), float(i)) + torch.arange(n).view(1, 1, 1, n, 1) / 10
        frames.append(new)
        evicted = vis.commit(new)
        assert evicted == (1 if i >= 3 else 0)
        live = torch.empty(2, 2, 1, vis.n_tokens, 2)
        vis.copy_live_to(live)
        assert torch.equal(live, torch.cat(frames[-3:], dim=3))
    assert vis.capacity == 12 and vis.next_pos == 23
    one = VisualKV(n_layers=1, max_frames=0, tokens_per_frame=4)     # frame_window 1
    assert one.commit(torch.zeros(1, 2, 1, 3, 2)) == 1 and one.n_tokens == 0
    assert one.next_pos == 3


def test_clone_is_independent_and_nbytes_counted(model):
    st = _preroll(model, 7, 5, 40, 1, INSTR)
    assert st.nbytes() > 0
    snap = st.clone()
    f = feats_for(model, 3, seed=8)
    model.add_notice(st, [9, 9])
    for t in range(3):
        model.step([st], f[:, t], clear_on_end=False)
    fresh = _preroll(model, 7, 5, 40, 1, INSTR)
    a = model.step([snap], f[:, 0], clear_on_end=False)[0]
    b = model.step([fresh], f[:, 0], clear_on_end=False)[0]
    assert torch.equal(a.waypoints, b.waypoints)
    assert snap.text.length == len(INSTR) and snap.vis.n_frames == 6


def test_step_under_inference_mode_then_no_grad(model):
    """Caches allocated under torch.inference_mode (as the server steps) stay writable by a
    later notice / step outside it."""
    st = model.new_state()
    f = feats_for(model, 3, seed=4)
    with torch.inference_mode():
        model.set_instruction(st, INSTR)
        model.step([st], f[:, 0], clear_on_end=False)
    model.add_notice(st, [3, 4])
    model.step([st], f[:, 1], clear_on_end=False)
    with torch.inference_mode():
        model.step([st], f[:, 2], clear_on_end=False)
    assert st.vis.n_frames == 2 and st.text.length == len(INSTR) + 2
