"""The training fast paths equal the reference: fused DDIA attention and the connector run on
LM frames only give the reference forward_clip's outputs on left-padded, ragged clips."""
from __future__ import annotations

import pytest
import torch

from vldrive.config import VLDriveConfig
from vldrive.losses import vldrive_loss
from vldrive.model import VLDrive


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return VLDrive(VLDriveConfig.from_name("vldrive-tiny"), with_reconstruction=True).eval()


def _clips(model, B=3, T=14, seed=0):
    g = torch.Generator().manual_seed(seed)
    e = model.cfg.encoder
    feats = torch.randn(B, T, e.n_tokens, e.d_model, generator=g)
    lens = [T, 9, 5]
    valid = torch.stack([torch.arange(T) >= T - n for n in lens])            # left padding
    lm = torch.stack([((T - 1 - torch.arange(T)) % 2) == 0 for _ in lens]) & valid
    texts = [[(0, [5, 6, 7, 8])], [(T - 9, [9, 10]), (T - 4, [11, 12, 13])],
             [(T - 5, [14, 15, 16])]]
    return feats, texts, lm, valid


@pytest.mark.parametrize("attention", ["ddia", "causal"])
@pytest.mark.parametrize("window", [40, 3])
def test_fused_lm_only_equals_reference(model, attention, window):
    model.cfg.lm.attention = attention
    try:
        feats, texts, lm, valid = _clips(model)
        with torch.no_grad():
            ref = model.forward_clip(feats, texts, lm_frames=lm, frame_valid=valid,
                                     window=window, sample=False)
            fast = model.forward_clip(feats, texts, lm_frames=lm, frame_valid=valid,
                                      window=window, sample=False, lm_only=True, fused=True)
    finally:
        model.cfg.lm.attention = "ddia"
    sup = ref.lm_frames
    torch.testing.assert_close(fast.waypoints[sup], ref.waypoints[sup], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fast.end_logits[sup], ref.end_logits[sup], atol=1e-5, rtol=1e-4)
    assert torch.equal(fast.connected, sup)
    assert torch.equal(fast.keep[sup], ref.keep[sup])
    assert fast.keep[~sup].sum() == 0


def test_lm_only_connector_losses_and_gradients(model):
    feats, texts, lm, valid = _clips(model, seed=1)
    model.train()
    try:
        torch.manual_seed(3)
        out = model.forward_clip(feats, texts, lm_frames=lm, frame_valid=valid, lm_only=True,
                                 fused=True)
        wp = torch.randn(out.waypoints.shape)
        end = torch.zeros(lm.shape, dtype=torch.long)
        terms = vldrive_loss(out, wp, end, model.cfg, frame_valid=valid)
        terms.total.backward()
    finally:
        model.eval()
        model.zero_grad(set_to_none=True)
    # the pruning term averages the kept ratio over connected frames only
    conn = out.connected
    expect = ((model.cfg.pruning.keep_ratio - out.keep.float().mean(-1)) ** 2)[conn].mean()
    torch.testing.assert_close(terms.prun, expect)
    assert terms.rec > 0


def _sliced_sequences(model, fv, counts, texts, lm_frames, rows):
    """The layout as the model built it before the one-gather table: a slice of fv per frame
    and an embedding lookup per text segment, concatenated clip by clip."""
    B, T = lm_frames.shape
    emb = model.lm.embed_tokens
    seqs = []
    for b in range(B):
        pieces, segs, si = [], list(texts[b]), 0
        for t in range(T):
            if not bool(lm_frames[b, t]):
                continue
            while si < len(segs) and segs[si][0] <= t:
                pieces.append(emb(torch.tensor(segs[si][1], dtype=torch.long)))
                si += 1
            pieces.append(fv[rows[b * T + t], :counts[b * T + t]])
        while si < len(segs):
            pieces.append(emb(torch.tensor(segs[si][1], dtype=torch.long)))
            si += 1
        seqs.append(torch.cat(pieces))
    return seqs


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_sequence_gather_equals_slicing(model, dtype):
    """The sequences gathered from one table are the per-frame slices, bit for bit, padding
    zero, and give the same gradients to F^v and the text embeddings."""
    g = torch.Generator().manual_seed(4)
    B, T, K, H = 3, 7, 5, model.cfg.lm.hidden
    lm = torch.rand(B, T, generator=g) < 0.6
    lm[:, -1] = True
    lm[2, :4] = False                                         # a shorter (left-padded) clip
    n_conn = int(lm.sum())
    perm = torch.randperm(n_conn, generator=g).tolist()       # compact rows, shuffled
    it = iter(perm)
    rows = [next(it) if bool(m) else -1 for m in lm.reshape(-1).tolist()]
    counts = [int(torch.randint(1, K + 1, (), generator=g)) if r >= 0 else 0 for r in rows]
    texts = [[(0, [5, 6, 7])], [(2, [9, 10]), (5, [11, 12, 13, 14])], [(6, [15])]]
    fv = torch.randn(n_conn, K, H, generator=g).to(dtype).requires_grad_()
    x, layout, last = model._build_sequences(fv, counts, texts, lm, rows)
    assert x.dtype == dtype
    ref = _sliced_sequences(model, fv, counts, texts, lm, rows)
    w = torch.randn(x.shape, generator=g)
    for b, s in enumerate(ref):
        n = s.shape[0]
        assert torch.equal(x[b, :n], s.to(dtype)), b
        assert not x[b, n:].any()
        assert int(layout.valid[b].sum()) == n
        # the last position of each LM frame is the last of its visual tokens
        for t in range(T):
            if bool(lm[b, t]):
                assert not bool(layout.is_text[b, last[b, t]])
    model.zero_grad(set_to_none=True)
    (x.float() * w).sum().backward()
    g_fast, g_emb_fast = fv.grad.clone(), model.lm.embed_tokens.weight.grad.clone()
    fv.grad = None
    model.zero_grad(set_to_none=True)
    sum((s.to(dtype).float() * w[b, :s.shape[0]]).sum() for b, s in enumerate(ref)).backward()
    torch.testing.assert_close(g_fast, fv.grad, rtol=0, atol=0)
    torch.testing.assert_close(g_emb_fast, model.lm.embed_tokens.weight.grad, rtol=1e-6,
                               atol=1e-6)
    model.zero_grad(set_to_none=True)
