"""The per-session LM caches (vldrive/kv_cache.py) on their own: the text cache's segments,
the visual ring buffer, the batched step layout (text [k | 0], cached frames [0 | R(k)],
padding zero) loaded all layers at once or group by group, and buffers made under inference
mode. (What the model computes with them: test_batched_ragged.py, test_incremental.py.)"""
import pytest
import torch

from model_helpers import clip_feats, decisive_model
from vldrive.kv_cache import StepKV, TextKV, VisualKV

L, NKV, D = 2, 2, 4                      # layers, kv heads, head width


def kv(n, seed):
    """Per layer K and V, each (nkv, n, d)."""
    g = torch.Generator().manual_seed(seed)
    return ([torch.randn(NKV, n, D, generator=g) for _ in range(L)],
            [torch.randn(NKV, n, D, generator=g) for _ in range(L)])


def test_text_segments_append_replace_truncate():
    t = TextKV(L, capacity=10)
    assert t.length == 0 and t.past() == ([], []) and t.nbytes() == 0
    k1, v1 = kv(3, 1)
    t.write_segment(k1, v1, arrival=0, replace=True)
    k2, v2 = kv(4, 2)
    t.write_segment(k2, v2, arrival=5)
    assert (t.length, t.segment_lengths, t.segment_arrivals) == (7, [3, 4], [0, 5])
    pk, pv = t.past()                                          # (L, nkv, 7, d)
    assert torch.equal(pk[1], torch.cat([k1[1], k2[1]], dim=1))
    assert torch.equal(pv[0], torch.cat([v1[0], v2[0]], dim=1))
    assert t.nbytes() == L * 2 * NKV * 10 * D * 4
    # a segment past the capacity is refused before anything changes
    k3, v3 = kv(4, 3)
    buf = t.buf.clone()
    with pytest.raises(ValueError, match=r"^text: 11 tokens exceed the cache capacity 10"):
        t.write_segment(k3, v3, arrival=6)
    assert torch.equal(t.buf, buf) and t.segment_lengths == [3, 4]
    t.truncate(1)                                              # notices go
    assert (t.length, t.segment_arrivals) == (3, [0])
    t.write_segment(k2, v2, arrival=9, replace=True)           # a new instruction
    assert (t.segment_lengths, t.segment_arrivals) == ([4], [9])
    assert torch.equal(t.past()[0][0], k2[0])


def test_text_clone_is_independent():
    t = TextKV(L, capacity=8)
    t.write_segment(*kv(3, 1), arrival=0, replace=True)
    c = t.clone()
    t.write_segment(*kv(2, 2), arrival=1)
    t.buf.zero_()
    assert c.segment_lengths == [3] and c.buf.abs().sum() > 0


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


def test_visual_room_clear_and_clone():
    vis = VisualKV(L, max_frames=2, tokens_per_frame=3)
    with pytest.raises(ValueError, match=r"^visual cache: a frame of 4 tokens exceeds the 3"):
        vis.check_room(4)
    vis.commit(torch.ones(L, 2, NKV, 3, D))
    c = vis.clone()
    vis.clear()
    assert (vis.n_frames, vis.n_tokens, vis.next_pos) == (0, 0, 0)
    assert (c.n_frames, c.n_tokens, c.next_pos) == (1, 3, 3)
    vis.commit(torch.zeros(L, 2, NKV, 2, D))
    assert c.buf[:, :, :, :3].eq(1).all()                       # the clone's rows kept


@pytest.mark.parametrize("max_bytes", [64 << 20, 1])          # all layers / one at a time
def test_step_layout(max_bytes):
    """Per session b: text rows [0, Lt_b) hold [k | 0] / [v | 0], cached visual rows from lt
    hold [0 | R(k)] / [v | 0] in ring order, everything else (padding, the new frame's rows
    before the LM writes them, the unused halves) is zero."""
    texts, viss = [TextKV(L, 8), TextKV(L, 8)], [VisualKV(L, 2, 3), VisualKV(L, 2, 3)]
    texts[0].write_segment(*kv(3, 1), arrival=0, replace=True)
    texts[1].write_segment(*kv(1, 2), arrival=0, replace=True)
    g = torch.Generator().manual_seed(3)
    frames = [torch.randn(L, 2, NKV, n, D, generator=g) for n in (3, 2, 2)]
    for f in frames:                                            # session 0: evicts, wraps
        viss[0].commit(f)
    assert viss[0].start + viss[0].n_tokens > viss[0].capacity
    lengths = [2, 3]                                            # the new frames' tokens
    s = StepKV(texts, viss, lengths, L, NKV, D, torch.float32, "cpu", max_bytes=max_bytes)
    assert (s.lt, s.lv, s.nmax, s.new_at, s.S) == (3, 4, 3, 7, 10)
    assert s.group == (L if max_bytes > 1 else 1)
    for li in range(L):
        lay = s.layer(li)                                       # (2, B, nkv, S, 2d)
        want = torch.zeros_like(lay)
        for b in range(2):
            tk, tv = texts[b].past()
            n = texts[b].length
            want[0, b, :, :n, :D], want[1, b, :, :n, :D] = tk[li], tv[li]
        live = torch.cat(frames[1:], dim=3)[li]                 # (2, nkv, 4, d), oldest first
        want[0, 0, :, 3:7, D:], want[1, 0, :, 3:7, :D] = live[0], live[1]
        assert torch.equal(lay, want), li


def test_caches_made_under_inference_mode_stay_writable():
    """Caches allocated under torch.inference_mode (as the server steps) stay writable by a
    later notice / step outside it."""
    model = decisive_model()
    INSTR = [5, 17, 33, 2, 9, 41]
    st = model.new_session()
    f = clip_feats(model, 3, seed=4)
    with torch.inference_mode():
        model.set_instruction(st, INSTR)
        model.step([st], f[:, 0], clear_on_end=False)
    model.add_notice(st, [3, 4])
    model.step([st], f[:, 1], clear_on_end=False)
    with torch.inference_mode():
        model.step([st], f[:, 2], clear_on_end=False)
    assert st.vis.n_frames == 2 and st.text.length == len(INSTR) + 2
    assert not st.text.buf.is_inference() and not st.vis.buf.is_inference()
