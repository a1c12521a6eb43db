"""The lite LM: causal mode equals transformers' LlamaModel; DDIA semantics; cached = full."""
import math

import pytest
import torch

from vldrive.config import LMConfig
from vldrive.lm import LiteLM, TokenLayout, apply_rope, rope_cos_sin

transformers = pytest.importorskip("transformers")


def small_lm_cfg(**kw):
    base = dict(vocab_size=97, hidden=64, n_layers=3, n_heads=8, n_kv_heads=2, ffn_dim=96,
                rope_theta=10000.0, norm_eps=1e-5)
    base.update(kw)
    return LMConfig(**base)


def hf_model(cfg: LMConfig):
    hc = transformers.LlamaConfig(vocab_size=cfg.vocab_size, hidden_size=cfg.hidden,
                                  intermediate_size=cfg.ffn_dim, num_hidden_layers=cfg.n_layers,
                                  num_attention_heads=cfg.n_heads,
                                  num_key_value_heads=cfg.n_kv_heads, rope_theta=cfg.rope_theta,
                                  rms_norm_eps=cfg.norm_eps, max_position_embeddings=512,
                                  attn_implementation="eager")
    torch.manual_seed(0)
    return transformers.LlamaModel(hc).eval()


def text_layout(B, L, causal_pos=True):
    z = torch.zeros(B, L, dtype=torch.long)
    return TokenLayout(torch.ones(B, L, dtype=torch.bool), torch.arange(L).expand(B, L), z,
                       z, z - 1, torch.ones(B, L, dtype=torch.bool))


def test_causal_mode_matches_transformers_llama():
    cfg = small_lm_cfg()
    ref = hf_model(cfg)
    ours = LiteLM(cfg)
    sd = {k: v for k, v in ref.state_dict().items() if "rotary" not in k}
    ours.load_state_dict(sd, strict=True)
    ids = torch.randint(0, cfg.vocab_size, (2, 23), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = ref(input_ids=ids).last_hidden_state
        got = ours.forward_full(ours.embed_tokens(ids), text_layout(2, 23), attention="causal")
    assert (got - want).abs().max().item() <= 1e-5


def _rand_layout():
    """[instr (5) | frame0 (3) | frame1 (4) | notice (2) | frame2 (3)] for one sequence."""
    is_text = [1] * 5 + [0] * 7 + [1] * 2 + [0] * 3
    pos = list(range(5)) + list(range(7)) + [5, 6] + list(range(7, 10))
    seg = [0] * 5 + [-1] * 7 + [1] * 2 + [-1] * 3
    arr = [0] * 5 + [0] * 3 + [1] * 4 + [2] * 2 + [2] * 3
    frame = [-1] * 5 + [0] * 3 + [1] * 4 + [-1] * 2 + [2] * 3
    t = lambda v, d=torch.long: torch.tensor([v], dtype=d)
    return TokenLayout(t(is_text, torch.bool), t(pos), t(seg), t(arr), t(frame),
                       torch.ones(1, len(pos), dtype=torch.bool))


def test_ddia_mask_semantics():
    lay = _rand_layout()
    allowed, plain = lay.ddia_masks(window=None)
    A, P = allowed[0], plain[0]
    # instruction tokens: bidirectional among themselves, never see vision or the notice
    assert A[0, :5].all() and not A[0, 5:].any()
    # notice tokens (12, 13): see instruction and each other (bidirectional), no vision
    assert A[12, :5].all() and A[12, 12:14].all() and not A[12, 5:12].any()
    assert not A[12, 14:].any()
    # frame-0 token 6 sees the instruction (plain), frame-0 tokens ≤ itself, nothing later
    assert A[6, :5].all() and P[6, :5].all() and A[6, 5:7].all() and not A[6, 7:].any()
    # frame-2 token sees the notice (plain), all earlier visual (RoPE), not later visual
    assert A[15, 12:14].all() and P[15, 12:14].all() and A[15, 5:12].all()
    assert not P[15, 5:12].any() and A[15, 14:16].all() and not A[15, 16]
    # frame-1 tokens do not see the notice (it arrived at frame 2)
    assert not A[8, 12:14].any()
    # window 2: frame 2 no longer sees frame 0
    allowed2, _ = lay.ddia_masks(window=2)
    assert not allowed2[0, 15, 5:8].any() and allowed2[0, 15, 8:12].all()


def test_ddia_cross_modal_is_position_free():
    """Shifting all visual positions by a constant leaves outputs unchanged (RoPE is relative
    within vision and absent across modalities); shifting text positions alone too."""
    cfg = small_lm_cfg()
    torch.manual_seed(0)
    lm = LiteLM(cfg).eval()
    lay = _rand_layout()
    x = torch.randn(1, lay.pos.shape[1], cfg.hidden)
    with torch.no_grad():
        a = lm.forward_full(x, lay)
        shifted = lay.pos + 37 * (~lay.is_text).long()
        b = lm.forward_full(x, TokenLayout(lay.is_text, shifted, lay.segment, lay.arrival,
                                           lay.frame, lay.valid))
    assert (a - b).abs().max() < 1e-4
    # while in causal mode (RoPE everywhere) the same shift changes the visual outputs
    with torch.no_grad():
        c = lm.forward_full(x, lay, attention="causal")
        d = lm.forward_full(x, TokenLayout(lay.is_text, shifted, lay.segment, lay.arrival,
                                           lay.frame, lay.valid), attention="causal")
    assert (c - d).abs().max() > 1e-3


def test_single_sdpa_trick_equals_two_score_sums():
    """[q | R(q)]·[k | 0] = q·k and [q | R(q)]·[0 | R(k)] = R(q)·R(k)."""
    g = torch.Generator().manual_seed(3)
    d = 16
    q, k = torch.randn(5, d, generator=g), torch.randn(7, d, generator=g)
    cos, sin = rope_cos_sin(torch.arange(12), d, 10000.0, torch.float32)
    rq, rk = apply_rope(q, cos[7:], sin[7:]), apply_rope(k, cos[:7], sin[:7])
    q2 = torch.cat([q, rq], -1)
    assert torch.allclose(q2 @ torch.cat([k, torch.zeros_like(k)], -1).T, q @ k.T, atol=1e-6)
    assert torch.allclose(q2 @ torch.cat([torch.zeros_like(rk), rk], -1).T, rq @ rk.T, atol=1e-6)


def test_prefill_text_matches_full_forward_text_tokens():
    """Text hidden states never depend on vision: per-segment prefill K/V equal the full pass's."""
    cfg = small_lm_cfg()
    torch.manual_seed(0)
    lm = LiteLM(cfg).eval()
    ids1, ids2 = torch.randint(0, 97, (6,)), torch.randint(0, 97, (4,))
    with torch.no_grad():
        k1, v1 = lm.prefill_text(ids1, [], [])
        k2, v2 = lm.prefill_text(ids2, k1, v1)
        # full pass over both segments as DDIA text: check by recomputing layer-0 K of seg 2
        x = lm.embed_tokens(torch.cat([ids1, ids2]))[None]
        blk = lm.layers[0]
        _, k, v = blk.self_attn.qkv(blk.input_layernorm(x))
    assert torch.allclose(k2[0], k[0, :, 6:], atol=1e-6)
    assert torch.allclose(v2[0], v[0, :, 6:], atol=1e-6)
