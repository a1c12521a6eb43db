"""Lite LLaMA with distance-decoupled instruction attention (DDIA).

Every path runs the same block loop (`LiteLM._blocks`: norm → q/k/v → attention → o_proj →
residual → MLP); they differ only in the attention function handed to it:

* `LiteLM.forward_full` — the reference / training path over a whole token sequence. The
  reference builds the DDIA mask explicitly from per-token attributes (`TokenLayout`) and
  computes two score matrices (with and without RoPE), picking the plain one for visual-query ×
  text-key pairs; ``fused=True`` is the training variant (one SDPA per layer). With
  ``attention="causal"`` it is a plain LLaMA (checked against `transformers`).
* `LiteLM.prefill_text` — one text segment against the earlier text (SDPA with RoPE).
* `LiteLM.step_visual` — the serving path: one new frame per session for a whole batch against
  the sessions' caches (`vldrive.kv_cache.StepKV`), ONE SDPA call per layer for all sessions:
  queries ``[q | R(q)]`` against keys ``[k_text | 0]`` and ``[0 | R(k_vis)]`` with an explicit
  1/sqrt(d) scale, so one softmax covers plain-text and rotated-visual scores exactly as the
  paper's eq. (ddia-t); a mask handles padding and causality within the new frame.

Because text never attends to vision and vision is causal, the cached path equals the full path.
No mutable state lives in these modules: caches are passed in (the step writes only into its
per-step `StepKV`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import LMConfig


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # computed in fp32 whatever the model dtype, as LLaMA does
        dtype = x.dtype
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(dtype)


def rope_cos_sin(positions: torch.Tensor, head_dim: int, theta: float, dtype: torch.dtype):
    """positions (..., L) integer → cos, sin (..., L, head_dim) in `dtype`."""
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.int64,
                                             device=positions.device).float() / head_dim))
    freqs = positions.float()[..., None] * inv_freq          # (..., L, d/2)
    emb = torch.cat((freqs, freqs), dim=-1)                  # (..., L, d)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (..., L, d), cos/sin broadcastable to it."""
    return x * cos + _rotate_half(x) * sin


class Attention(nn.Module):
    def __init__(self, cfg: LMConfig):
        super().__init__()
        self.n_heads, self.n_kv, self.d = cfg.n_heads, cfg.n_kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.hidden, cfg.n_heads * self.d, bias=False)
        self.k_proj = nn.Linear(cfg.hidden, cfg.n_kv_heads * self.d, bias=False)
        self.v_proj = nn.Linear(cfg.hidden, cfg.n_kv_heads * self.d, bias=False)
        self.o_proj = nn.Linear(cfg.n_heads * self.d, cfg.hidden, bias=False)

    def qkv(self, h: torch.Tensor):
        """h (..., L, H) → q (..., nh, L, d), k/v (..., nkv, L, d)."""
        *lead, L, _ = h.shape
        q = self.q_proj(h).view(*lead, L, self.n_heads, self.d).transpose(-2, -3)
        k = self.k_proj(h).view(*lead, L, self.n_kv, self.d).transpose(-2, -3)
        v = self.v_proj(h).view(*lead, L, self.n_kv, self.d).transpose(-2, -3)
        return q, k, v


class MLP(nn.Module):
    def __init__(self, cfg: LMConfig):
        super().__init__()
        self.gate_proj = nn.Linear(cfg.hidden, cfg.ffn_dim, bias=False)
        self.up_proj = nn.Linear(cfg.hidden, cfg.ffn_dim, bias=False)
        self.down_proj = nn.Linear(cfg.ffn_dim, cfg.hidden, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class Block(nn.Module):
    def __init__(self, cfg: LMConfig):
        super().__init__()
        self.input_layernorm = RMSNorm(cfg.hidden, cfg.norm_eps)
        self.self_attn = Attention(cfg)
        self.post_attention_layernorm = RMSNorm(cfg.hidden, cfg.norm_eps)
        self.mlp = MLP(cfg)


@dataclass
class TokenLayout:
    """Per-token attributes of a (padded) batch of LM sequences, all (B, L).

    is_text:  text token (else visual).
    pos:      RoPE position — within its modality for DDIA, global sequence index for causal.
    segment:  text segment index (text tokens), -1 for visual tokens.
    arrival:  text: session frame index at which its segment arrived (instruction: 0);
              visual: session frame index of its frame.
    frame:    visual: index of its frame among the LM frames (for the window), -1 for text.
    valid:    False for padding.
    """
    is_text: torch.Tensor
    pos: torch.Tensor
    segment: torch.Tensor
    arrival: torch.Tensor
    frame: torch.Tensor
    valid: torch.Tensor

    def ddia_masks(self, window: int | None):
        """→ allowed (B, L, L) bool and plain (B, L, L) bool (score without RoPE)."""
        L = self.is_text.shape[1]
        tq, tk = self.is_text[:, :, None], self.is_text[:, None, :]
        vq, vk = ~tq, ~tk
        # text query: own segment (bidirectional) and earlier segments, never vision
        text_text = tq & tk & (self.segment[:, None, :] <= self.segment[:, :, None])
        # visual query: all text that had arrived by its frame (plain q·k, no RoPE)
        vis_text = vq & tk & (self.arrival[:, None, :] <= self.arrival[:, :, None])
        # visual query → visual keys: causal in sequence order, within the frame window
        order = torch.arange(L, device=self.is_text.device)
        causal = order[None, None, :] <= order[None, :, None]
        vis_vis = vq & vk & causal
        if window is not None:
            vis_vis = vis_vis & (self.frame[:, None, :] > self.frame[:, :, None] - window)
        allowed = (text_text | vis_text | vis_vis) & self.valid[:, None, :] & self.valid[:, :, None]
        # padded queries attend to themselves only, so softmax never sees an empty row
        eye = torch.eye(L, dtype=torch.bool, device=self.is_text.device)[None]
        allowed = allowed | (eye & ~self.valid[:, :, None])
        return allowed, vis_text

    def causal_masks(self):
        L = self.is_text.shape[1]
        order = torch.arange(L, device=self.is_text.device)
        causal = (order[None, :] <= order[:, None])[None]
        allowed = causal & self.valid[:, None, :]
        eye = torch.eye(L, dtype=torch.bool, device=self.is_text.device)[None]
        allowed = allowed | (eye & ~self.valid[:, :, None])
        return allowed, torch.zeros_like(allowed)


def _heads(t: torch.Tensor, n: int, d: int) -> torch.Tensor:
    """(..., L, n·d) → (..., n, L, d) (a view)."""
    return t.unflatten(-1, (n, d)).transpose(-2, -3)


class LiteLM(nn.Module):
    """LLaMA decoder stack (HF key names under `embed_tokens`, `layers.i`, `norm`)."""

    def __init__(self, cfg: LMConfig):
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden)
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(cfg.hidden, cfg.norm_eps)

    # ------------------------------------------------------------------ the one block loop
    def _blocks(self, x: torch.Tensor, attend) -> torch.Tensor:
        """Every path's layer loop: x (..., L, H) → (..., L, H), not final-normed.

        attend(layer, q, k, v) gets the projections q (..., L, nh·d), k/v (..., L, nkv·d) of
        the normed input and returns the attention output (..., L, nh·d); the paths differ
        only in it (which keys, which mask, where RoPE applies, which K/V it keeps)."""
        for li, blk in enumerate(self.layers):
            a = blk.self_attn
            h = blk.input_layernorm(x)
            x = x + a.o_proj(attend(li, a.q_proj(h), a.k_proj(h), a.v_proj(h)))
            x = x + blk.mlp(blk.post_attention_layernorm(x))
        return x

    # ------------------------------------------------------------------ full (reference) path
    def forward_full(self, x: torch.Tensor, layout: TokenLayout, window: int | None = None,
                     attention: str | None = None, fused: bool = False) -> torch.Tensor:
        """x (B, L, H) embedded tokens → final-normed hidden states (B, L, H).

        fused=False: the reference — both score matrices explicitly, picked per pair.
        fused=True (training): one fused SDPA per layer. The DDIA score of a pair is
        vis_i·txt_j·(q·k) + vis_j·(Rq·Rk) + txt_i·txt_j·(Rq·Rk) (plain only from a visual
        query to a text key; text never attends to vision), i.e. the dot product of
        Q' = [vis·q | Rq | txt·Rq] and K' = [txt·k | vis·Rk | txt·Rk]
        (3d wide; V zero-padded to 3d so the CPU flash kernel applies); equal to the
        reference up to float rounding, without the L×L float tensors in the autograd graph."""
        mode = attention or self.cfg.attention
        allowed, plain = layout.causal_masks() if mode == "causal" else layout.ddia_masks(window)
        allowed, plain = allowed[:, None], plain[:, None]            # (B, 1, L, L)
        cos, sin = rope_cos_sin(layout.pos, self.cfg.head_dim, self.cfg.rope_theta, x.dtype)
        cos, sin = cos[:, None], sin[:, None]                         # (B, 1, L, d)
        d, nh, nkv = self.cfg.head_dim, self.cfg.n_heads, self.cfg.n_kv_heads
        scale = 1.0 / math.sqrt(d)
        rep = nh // nkv
        B, L, _ = x.shape

        def reference(li, q, k, v):
            q, k, v = _heads(q, nh, d), _heads(k, nkv, d), _heads(v, nkv, d)  # (B, nh|nkv, L, d)
            k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
            rq, rk = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
            s_rope = (rq @ rk.transpose(-1, -2)).float() * scale      # (B, nh, L, L)
            if mode == "causal":
                scores = s_rope
            else:
                s_plain = (q @ k.transpose(-1, -2)).float() * scale
                scores = torch.where(plain, s_plain, s_rope)
            scores = scores.masked_fill(~allowed, float("-inf"))
            att = torch.softmax(scores, dim=-1).to(v.dtype)
            return (att @ v).transpose(1, 2).reshape(B, L, -1)       # (B, L, nh·d)

        txt = layout.is_text[:, None, :, None].to(x.dtype)            # (B, 1, L, 1)
        vis = 1.0 - txt

        def fused_sdpa(li, q, k, v):
            q, k, v = _heads(q, nh, d), _heads(k, nkv, d), _heads(v, nkv, d)
            k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
            rq, rk = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
            if mode == "causal":
                qq, kk = rq, rk
            else:
                # per query i: vis_i + txt_i = 1; per key j likewise (see the docstring)
                qq = torch.cat([q * vis, rq, rq * txt], -1)
                kk = torch.cat([k * txt, rk * vis, rk * txt], -1)     # (B, nh, L, 3d)
            w = qq.shape[-1]
            vv = F.pad(v, (0, w - d)) if w != d else v
            o = F.scaled_dot_product_attention(qq, kk, vv, attn_mask=allowed,
                                               scale=scale)[..., :d]
            return o.transpose(1, 2).reshape(B, L, -1)

        return self.norm(self._blocks(x, fused_sdpa if fused else reference))

    # ------------------------------------------------------------------ cached (serving) path
    def prefill_text(self, ids: torch.Tensor, past_k, past_v):
        """Compute one new text segment's per-layer K/V against the earlier text.

        ids (n,) token ids at text positions Lt..Lt+n-1.
        past_k/v: indexable per layer (a list or a (n_layers, …) tensor) of (nkv, Lt, d); K
        unrotated. → new per-layer K (unrotated) and V, each (nkv, n, d).
        A text query sees its own segment bidirectionally and all earlier text, with RoPE.
        """
        d, nh, nkv = self.cfg.head_dim, self.cfg.n_heads, self.cfg.n_kv_heads
        x = self.embed_tokens(ids)                                   # (n, H)
        n = ids.shape[0]
        lt = past_k[0].shape[1] if len(past_k) else 0
        pos_all = torch.arange(lt + n, device=ids.device)
        cos, sin = rope_cos_sin(pos_all, d, self.cfg.rope_theta, x.dtype)   # (Lt+n, d)
        new_k, new_v = [], []

        def text_attention(li, q, k, v):
            q, k, v = _heads(q, nh, d), _heads(k, nkv, d), _heads(v, nkv, d)  # (nh|nkv, n, d)
            new_k.append(k)
            new_v.append(v)
            k_all = torch.cat([past_k[li], k], dim=1) if lt else k   # (nkv, Lt+n, d)
            v_all = torch.cat([past_v[li], v], dim=1) if lt else v
            rq = apply_rope(q, cos[lt:], sin[lt:])
            rk = apply_rope(k_all, cos, sin)
            o = F.scaled_dot_product_attention(rq[None], rk[None], v_all[None],
                                               enable_gqa=True)[0]   # (nh, n, d)
            return o.transpose(0, 1).reshape(n, -1)

        self._blocks(x, text_attention)
        return new_k, new_v

    def step_visual(self, x: torch.Tensor, lengths: list[int], start_pos: list[int],
                    kv) -> torch.Tensor:
        """One new frame per session, batched over sessions with ragged token counts.

        x (T = Σ n_b, H): the sessions' new visual tokens, concatenated.
        lengths: n_b per session; start_pos: visual RoPE position of each session's first token.
        kv: a `vldrive.kv_cache.StepKV` — per session its text K (unrotated) / V and cached
        visual K (rotated) / V, padded; each layer writes the new frame's K (rotated) / V into
        its rows [kv.new_at, kv.new_at + n_b), where the caller commits them from.
        → final-normed hidden (T, H).

        Dense layers run on all sessions' tokens at once; attention runs once per layer for the
        whole batch: the queries, grouped per KV head as (B, nkv, rep·nmax, d) (GQA without
        repeating K/V), score the text keys plainly (q·k) and the visual keys with RoPE
        (R(q)·R(k)); the two blocks are concatenated, masked (padding; causal within the new
        frame) and go through ONE softmax with scale 1/sqrt(d) — the paper's eq. (ddia-t).
        """
        d, nh, nkv = self.cfg.head_dim, self.cfg.n_heads, self.cfg.n_kv_heads
        rep = nh // nkv
        B, T, dev = len(lengths), x.shape[0], x.device
        nmax, lt, new_at, S = kv.nmax, kv.lt, kv.new_at, kv.S
        R = rep * nmax
        scale = 1.0 / math.sqrt(d)
        # per packed token: its session and index within its frame
        lens = torch.tensor(lengths, device=dev)
        sess = torch.repeat_interleave(torch.arange(B, device=dev), lens, output_size=T)
        first = torch.cumsum(lens, 0) - lens
        idx = torch.arange(T, device=dev) - first[sess]
        pos = torch.tensor(start_pos, device=dev)[sess] + idx
        cos, sin = rope_cos_sin(pos, d, self.cfg.rope_theta, x.dtype)
        cos, sin = cos[:, None], sin[:, None]                         # (T, 1, d)
        # query rows (token·nh + head) in the grouped layout [b, g, r, i]; padding repeats the
        # session's first token (its rows are masked like any other and dropped at the end)
        i_ = torch.arange(nmax, device=dev)
        tok = first[:, None] + torch.minimum(i_[None], lens[:, None] - 1)          # (B, nmax)
        head = torch.arange(nh, device=dev).view(nkv, rep)
        q_rows = (tok[:, None, None, :] * nh + head[None, :, :, None]).reshape(-1)
        # new rows in kv.layer(li) viewed as (2·B·nkv·S·2, d): K into the second half of key
        # rows, V into the first half of value rows, for packed (token, kv head)
        slot = ((sess[:, None] * nkv + torch.arange(nkv, device=dev)) * S
                + new_at + idx[:, None]).reshape(-1)
        new_rows = torch.cat([2 * slot + 1, 2 * (slot + B * nkv * S)])
        # mask (B, 1, rep·nmax, S), additive: text rows < Lt_b, cached visual rows < Lv_b,
        # new-frame rows causal (j ≤ i, so a padded query row still sees row 0)
        j = torch.arange(S, device=dev)
        t_len = torch.tensor(kv.text_len, device=dev)[:, None, None]
        v_len = torch.tensor(kv.vis_len, device=dev)[:, None, None]
        jj, ii = j[None, None, :], i_[None, :, None]
        allowed = torch.where(jj < lt, jj < t_len,
                              torch.where(jj < new_at, jj - lt < v_len, jj - new_at <= ii))
        mask = torch.zeros(allowed.shape, dtype=x.dtype, device=dev)
        mask = mask.masked_fill_(~allowed, float("-inf"))[:, None, None]       # (B,1,1,nmax,S)
        mask = mask.expand(B, 1, rep, nmax, S).reshape(B, 1, R, S)

        def ddia_visual(li, q, k, v):
            q, k, v = q.view(T, nh, d), k.view(T, nkv, d), v.view(T, nkv, d)
            rq, rk = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
            kv.put_new(li, new_rows, torch.cat([rk, v]))
            layer = kv.layer(li)                                      # (2, B, nkv, S, 2d)
            q2 = torch.cat([q, rq], -1).view(-1, 2 * d)               # (T·nh, 2d) [q | R(q)]
            q2 = q2.index_select(0, q_rows).view(B, nkv, R, 2 * d)
            o = F.scaled_dot_product_attention(q2, layer[0], layer[1], attn_mask=mask,
                                               scale=scale)           # (B, nkv, R, 2d)
            o = o.unflatten(2, (rep, nmax))[sess, :, :, idx, :d]      # (T, nkv, rep, d)
            return o.reshape(T, nh * d)

        return self.norm(self._blocks(x, ddia_visual))
