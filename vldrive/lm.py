"""Lite LLaMA with distance-decoupled instruction attention (DDIA).

Two execution paths share the weights:

* `LiteLM.forward_full` — the reference / training path over a whole token sequence. It builds
  the DDIA mask explicitly from per-token attributes (`TokenLayout`) and computes two score
  matrices (with and without RoPE), picking the plain one for visual-query × text-key pairs.
  With ``attention="causal"`` it is a plain LLaMA (checked against `transformers`).
* `LiteLM.prefill_text` / `LiteLM.step_visual` — the serving path over a per-session KV cache
  (`vldrive.kv_cache`). A visual query runs as ONE SDPA call: queries ``[q | R(q)]`` against keys
  ``[k_text | 0]`` and ``[0 | R(k_vis)]`` with an explicit 1/sqrt(d) scale, so one softmax covers
  plain-text and rotated-visual scores exactly as the paper's eq. (ddia-t).

Because text never attends to vision and vision is causal, the cached path equals the full path.
No mutable state lives in these modules: caches are passed in and new K/V are returned.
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


class LiteLM(nn.Module):
    """LLaMA decoder stack (HF key names under `embed_tokens`, `layers.i`, `norm`)."""

    def __init__(self, cfg: LMConfig):
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden)
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(cfg.hidden, cfg.norm_eps)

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
        if fused:
            return self._forward_fused(x, layout, window, mode)
        allowed, plain = layout.causal_masks() if mode == "causal" else layout.ddia_masks(window)
        allowed, plain = allowed[:, None], plain[:, None]            # (B, 1, L, L)
        cos, sin = rope_cos_sin(layout.pos, self.cfg.head_dim, self.cfg.rope_theta, x.dtype)
        cos, sin = cos[:, None], sin[:, None]                         # (B, 1, L, d)
        scale = 1.0 / math.sqrt(self.cfg.head_dim)
        rep = self.cfg.n_heads // self.cfg.n_kv_heads
        B, L, _ = x.shape
        for blk in self.layers:
            q, k, v = blk.self_attn.qkv(blk.input_layernorm(x))     # (B, nh|nkv, L, d)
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
            o = (att @ v).transpose(1, 2).reshape(B, L, -1)          # (B, L, nh·d)
            x = x + blk.self_attn.o_proj(o)
            x = x + blk.mlp(blk.post_attention_layernorm(x))
        return self.norm(x)

    def _forward_fused(self, x: torch.Tensor, layout: TokenLayout, window: int | None,
                       mode: str) -> torch.Tensor:
        allowed, _ = layout.causal_masks() if mode == "causal" else layout.ddia_masks(window)
        allowed = allowed[:, None]                                    # (B, 1, L, L)
        cos, sin = rope_cos_sin(layout.pos, self.cfg.head_dim, self.cfg.rope_theta, x.dtype)
        cos, sin = cos[:, None], sin[:, None]                         # (B, 1, L, d)
        d = self.cfg.head_dim
        rep = self.cfg.n_heads // self.cfg.n_kv_heads
        B, L, _ = x.shape
        txt = layout.is_text[:, None, :, None].to(x.dtype)            # (B, 1, L, 1)
        vis = 1.0 - txt
        for blk in self.layers:
            q, k, v = blk.self_attn.qkv(blk.input_layernorm(x))     # (B, nh|nkv, L, d)
            k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
            rq, rk = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
            if mode == "causal":
                qq, kk = rq, rk
            else:
                # per query i: vis_i + txt_i = 1; per key j likewise (see the docstring)
                qq = torch.cat([q * vis.to(q.dtype), rq, rq * txt.to(q.dtype)], -1)
                kk = torch.cat([k * txt.to(k.dtype), rk * vis.to(k.dtype), rk * txt.to(k.dtype)],
                               -1)                                    # (B, nh, L, 3d)
            w = qq.shape[-1]
            vv = F.pad(v, (0, w - d)) if w != d else v
            o = F.scaled_dot_product_attention(qq, kk, vv, attn_mask=allowed,
                                               scale=1.0 / math.sqrt(d))[..., :d]
            x = x + blk.self_attn.o_proj(o.transpose(1, 2).reshape(B, L, -1))
            x = x + blk.mlp(blk.post_attention_layernorm(x))
        return self.norm(x)

    # ------------------------------------------------------------------ cached (serving) path
    def prefill_text(self, ids: torch.Tensor, past_k: list[torch.Tensor],
                     past_v: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Compute one new text segment's per-layer K/V against the earlier text.

        ids (n,) token ids at text positions len(past)..len(past)+n-1.
        past_k/v: per layer (nkv, Lt, d); K unrotated.
        → new per-layer K (unrotated) and V, each (nkv, n, d).
        A text query sees its own segment bidirectionally and all earlier text, with RoPE.
        """
        d, theta = self.cfg.head_dim, self.cfg.rope_theta
        dtype = self.embed_tokens.weight.dtype
        x = self.embed_tokens(ids)                                   # (n, H)
        n = ids.shape[0]
        lt = past_k[0].shape[1] if past_k else 0
        pos_all = torch.arange(lt + n, device=ids.device)
        cos, sin = rope_cos_sin(pos_all, d, theta, dtype)            # (Lt+n, d)
        new_k, new_v = [], []
        for i, blk in enumerate(self.layers):
            q, k, v = blk.self_attn.qkv(blk.input_layernorm(x))     # (nh, n, d), (nkv, n, d)
            k_all = torch.cat([past_k[i], k], dim=1) if lt else k     # (nkv, Lt+n, d)
            v_all = torch.cat([past_v[i], v], dim=1) if lt else v
            rq = apply_rope(q, cos[lt:], sin[lt:])
            rk = apply_rope(k_all, cos, sin)
            o = F.scaled_dot_product_attention(rq[None], rk[None], v_all[None],
                                               enable_gqa=True)[0]   # (nh, n, d)
            x = x + blk.self_attn.o_proj(o.transpose(0, 1).reshape(n, -1))
            x = x + blk.mlp(blk.post_attention_layernorm(x))
            new_k.append(k)
            new_v.append(v)
        return new_k, new_v

    def step_visual(self, x: torch.Tensor, lengths: list[int], start_pos: list[int],
                    text_kv: list, vis_kv: list) -> tuple[torch.Tensor, list, list]:
        """One new frame per session, batched over sessions with ragged token counts.

        x (sum n_b, H): the sessions' new visual tokens, concatenated.
        lengths: n_b per session; start_pos: visual RoPE position of each session's first token.
        text_kv[b]: (list of per-layer K2 (nkv, Lt, 2d) = [k | 0], list of V2 = [v | 0])
        vis_kv[b]:  (list of per-layer K2 (nkv, Lv, 2d) = [0 | R(k)], list of V2 = [v | 0])
        → final-normed hidden (sum n_b, H), new K2 rows per session per layer, new V rows.
        Dense layers run on all sessions' tokens at once; attention runs per session (its keys
        are that session's cache), one SDPA call each.
        """
        d, theta = self.cfg.head_dim, self.cfg.rope_theta
        dtype = x.dtype
        scale = 1.0 / math.sqrt(d)
        rope = []
        for n, p in zip(lengths, start_pos):
            pos = torch.arange(p, p + n, device=x.device)
            rope.append(rope_cos_sin(pos, d, theta, dtype))           # (n, d) each
        new_k = [[] for _ in lengths]
        new_v = [[] for _ in lengths]
        causal = [torch.ones(n, n, dtype=torch.bool, device=x.device).tril() for n in lengths]
        for li, blk in enumerate(self.layers):
            q, k, v = blk.self_attn.qkv(blk.input_layernorm(x))     # (nh, S, d), (nkv, S, d)
            outs, off = [], 0
            for b, n in enumerate(lengths):
                qb, kb, vb = q[:, off:off + n], k[:, off:off + n], v[:, off:off + n]
                cos, sin = rope[b]
                rq, rk = apply_rope(qb, cos, sin), apply_rope(kb, cos, sin)
                k2_new = torch.cat([torch.zeros_like(rk), rk], dim=-1)        # (nkv, n, 2d)
                # V is stored zero-padded to 2d as well: equal q/k/v widths let SDPA use its
                # fused CPU kernel (unequal widths fall back to the slow unfused path)
                v2_new = torch.cat([vb, torch.zeros_like(vb)], dim=-1)        # (nkv, n, 2d)
                tk, tv = text_kv[b][0][li], text_kv[b][1][li]
                ck, cv = vis_kv[b][0][li], vis_kv[b][1][li]
                keys = torch.cat([tk, ck, k2_new], dim=1)                     # (nkv, S_b, 2d)
                vals = torch.cat([tv, cv, v2_new], dim=1)                     # (nkv, S_b, 2d)
                q2 = torch.cat([qb, rq], dim=-1)                              # (nh, n, 2d)
                prefix = tk.shape[1] + ck.shape[1]
                mask = torch.cat([torch.ones(n, prefix, dtype=torch.bool, device=x.device),
                                  causal[b]], dim=1)                          # (n, S_b)
                o = F.scaled_dot_product_attention(q2[None], keys[None], vals[None],
                                                   attn_mask=mask, scale=scale,
                                                   enable_gqa=True)[0]       # (nh, n, 2d)
                outs.append(o[..., :d].transpose(0, 1).reshape(n, -1))
                new_k[b].append(k2_new)
                new_v[b].append(v2_new)
                off += n
            x = x + blk.self_attn.o_proj(torch.cat(outs, dim=0))
            x = x + blk.mlp(blk.post_attention_layernorm(x))
        return self.norm(x), new_k, new_v
