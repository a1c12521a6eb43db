"""Incremental serving steps equal the full forward over the same sequence (fp32, ≤ 1e-4).

A notice or instruction change reaches the model either between frames (`add_notice` /
`set_instruction`) or with its frame (`step(..., notices=, instructions=)`, as the server
sends it); `via` runs the equivalence tests both ways."""
import pytest
import torch

from model_helpers import decisive_model

TOL = 1e-4


@pytest.fixture(scope="module")
def model():
    return decisive_model()


def clip_feats(model, T, seed):
    g = torch.Generator().manual_seed(seed)
    e = model.cfg.encoder
    return torch.randn(1, T, e.n_tokens, e.d_model, generator=g)


INSTR = [5, 17, 33, 2, 9, 41]
NOTICE = [7, 8, 99]


def run_stream(model, feats, *, window, stride, notice_at=None, instr=INSTR, via="between"):
    st = model.new_session(frame_window=window, lm_frame_stride=stride)
    model.set_instruction(st, instr)
    outs = []
    for t in range(feats.shape[1]):
        notice = NOTICE if notice_at is not None and t == notice_at else None
        if notice is not None and via == "between":
            model.add_notice(st, notice)
            notice = None
        outs.append(model.step([st], feats[:, t], clear_on_end=False, notices=[notice])[0])
    return st, outs


def texts_for(notice_at):
    segs = [(0, INSTR)]
    if notice_at is not None:
        segs.append((notice_at, NOTICE))
    return [segs]


@pytest.mark.parametrize("via", ["between", "step"])
@pytest.mark.parametrize("window,notice_at", [(1000, None), (1000, 20), (40, 20)])
def test_stride1_stream_equals_full(model, window, notice_at, via):
    T = 60
    feats = clip_feats(model, T, seed=window + (notice_at or 0))
    st, outs = run_stream(model, feats, window=window, stride=1, notice_at=notice_at, via=via)
    with torch.no_grad():
        full = model.forward_clip(feats, texts_for(notice_at), window=window, sample=False)
    counts = set()
    for t, o in enumerate(outs):
        assert (o.waypoints - full.waypoints[0, t]).abs().max().item() <= TOL, t
        assert (o.end_logits - full.end_logits[0, t]).abs().max().item() <= TOL, t
        assert o.kept_tokens == int(full.keep[0, t].sum())
        counts.add(o.kept_tokens)
    assert len(counts) > 2, "kept counts should vary per frame"
    if window < T:
        assert st.vis.n_frames == window - 1
        assert sum(o.evicted_frames for o in outs) == T - (window - 1)
    else:
        assert st.vis.n_frames == T
    assert st.frames_seen == T and len(st.memory) == model.cfg.mefa.memory_frames


def test_window_changes_outputs(model):
    """Sanity: the window matters (else the eviction test above proves nothing)."""
    feats = clip_feats(model, 50, seed=1)
    with torch.no_grad():
        a = model.forward_clip(feats, texts_for(None), window=1000, sample=False)
        b = model.forward_clip(feats, texts_for(None), window=40, sample=False)
    assert (a.waypoints[0, :40] - b.waypoints[0, :40]).abs().max() < 1e-5
    assert (a.waypoints[0, 45:] - b.waypoints[0, 45:]).abs().max() > 1e-4


@pytest.mark.parametrize("via", ["between", "step"])
@pytest.mark.parametrize("window", [1000, 10])
def test_stride2_newest_predicted_committed_on_stride(model, window, via):
    T = 30
    feats = clip_feats(model, T, seed=7)
    st, outs = run_stream(model, feats, window=window, stride=2, notice_at=9, via=via)
    for t, o in enumerate(outs):
        assert o.committed == (t % 2 == 0)
        lm_frames = torch.tensor([[(f % 2 == 0 and f < t) or f == t for f in range(T)]])
        with torch.no_grad():
            full = model.forward_clip(feats, texts_for(9), lm_frames=lm_frames,
                                      window=window, sample=False)
        assert (o.waypoints - full.waypoints[0, t]).abs().max().item() <= TOL, t
        assert (o.end_logits - full.end_logits[0, t]).abs().max().item() <= TOL, t
    assert st.vis.n_frames == min(T // 2, window - 1)


def test_memory_bank_takes_every_frame_and_matters(model):
    """With stride 2 the memory bank still holds the last Z frames (odd ones included), and
    the history changes the prediction (TE is live)."""
    feats = clip_feats(model, 12, seed=3)
    st, _ = run_stream(model, feats, window=40, stride=2)
    z = model.cfg.mefa.memory_frames
    assert len(st.memory) == z
    assert torch.equal(torch.stack(list(st.memory)), feats[0, -z:])
    fresh = model.new_session()
    model.set_instruction(fresh, INSTR)
    with torch.no_grad():
        a = model.step([st.clone()], feats[:, -1], clear_on_end=False)[0]
        b = model.step([fresh], feats[:, -1], clear_on_end=False)[0]
    assert (a.waypoints - b.waypoints).abs().max() > 1e-5


def test_batched_steps_equal_alone(model):
    """Three sessions with different histories, text and kept counts, stepped together."""
    T = 8
    feats = [clip_feats(model, T, seed=s) for s in (11, 12, 13)]
    instrs = [INSTR, [3, 4], [60, 61, 62, 63, 64, 65, 66, 67, 68]]
    alone, together = [], []
    for f, ins in zip(feats, instrs):
        st, outs = run_stream(model, f, window=5, stride=2, instr=ins)
        alone.append((st, outs))
    states = []
    for ins in instrs:
        s = model.new_session(frame_window=5, lm_frame_stride=2)
        model.set_instruction(s, ins)
        states.append(s)
    for t in range(T):
        if t == 3:
            model.add_notice(states[1], NOTICE)
        batch = torch.cat([f[:, t] for f in feats], dim=0)
        together.append(model.step(states, batch, clear_on_end=False))
    # session 1 got a notice at frame 3 in the batched run; redo its alone run the same way
    st1, outs1 = run_stream(model, feats[1], window=5, stride=2, notice_at=3, instr=instrs[1])
    alone[1] = (st1, outs1)
    kept_sets = set()
    for t in range(T):
        ks = tuple(together[t][b].kept_tokens for b in range(3))
        kept_sets.add(len(set(ks)))
        for b in range(3):
            a, g = alone[b][1][t], together[t][b]
            assert a.kept_tokens == g.kept_tokens
            assert (a.waypoints - g.waypoints).abs().max().item() <= 1e-5
            assert (a.end_logits - g.end_logits).abs().max().item() <= 1e-5
    assert max(kept_sets) > 1, "batches should be ragged"


def test_end_of_instruction_clears_cache_and_notice(model):
    feats = clip_feats(model, 6, seed=5)
    st = model.new_session()
    model.set_instruction(st, INSTR)
    model.add_notice(st, NOTICE)
    for t in range(5):
        model.step([st], feats[:, t], clear_on_end=False)
    assert st.vis.n_frames == 3 and len(st.text.segment_lengths) == 2
    thr = model.cfg.end_threshold
    model.cfg.end_threshold = 1e-6      # force the flag to fire
    try:
        r = model.step([st], feats[:, 5])[0]
    finally:
        model.cfg.end_threshold = thr
    assert r.end_fired
    assert st.vis.n_frames == 0 and st.vis.next_pos == 0
    assert st.text.segment_lengths == [len(INSTR)] and st.text_ids == [INSTR]
    assert len(st.memory) == 6          # the memory bank survives
    assert st.commits_next              # the next frame starts a new LM sequence


@pytest.mark.parametrize("via", ["between", "step"])
def test_instruction_change_clears_visual_keeps_memory(model, via):
    feats = clip_feats(model, 5, seed=6)
    st, _ = run_stream(model, feats, window=40, stride=1)
    nxt = clip_feats(model, 1, seed=99)
    if via == "between":
        model.set_instruction(st, [1, 2, 3])
        assert st.vis.n_frames == 0 and len(st.memory) == 5 and st.text_ids == [[1, 2, 3]]
        r = model.step([st], nxt[:, 0], clear_on_end=False)[0]
    else:               # the frame carries the instruction: applied before the frame, inside
        r = model.step([st], nxt[:, 0], clear_on_end=False, instructions=[[1, 2, 3]])[0]
        assert st.vis.n_frames == 1 and len(st.memory) == 6 and st.text_ids == [[1, 2, 3]]
    # the next step equals a full forward over a fresh sequence with the same memory history
    allf = torch.cat([feats, nxt], dim=1)
    lm_frames = torch.tensor([[False] * 5 + [True]])
    with torch.no_grad():
        full = model.forward_clip(allf, [[(0, [1, 2, 3])]], lm_frames=lm_frames, sample=False)
    assert (r.waypoints - full.waypoints[0, 5]).abs().max().item() <= TOL
