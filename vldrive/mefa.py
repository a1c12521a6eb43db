"""MEFA: memory-enhanced feature aggregation.

Memory bank rule (the same in training and serving): B_i holds the previous min(i, Z) frames'
encoder features of the session (every sensor frame, not only LM frames). Its average B_avg is
the mean over those frames; for the very first frame (empty bank) B_avg = F_i, so TE sees
"no motion" rather than an arbitrary zero history.

TE_i = MLP([F_i; B_avg]) (eq. 6). A BLIP-2-style Q-Former aggregates F_i + TE_i (keys/values,
through cross-attention every `cross_attention_freq` layers) into one output per KEPT token:
the kept tokens are the queries (not learned queries), and the result is projected to the LM
width. Unlike LMDrive's BERT Q-Former there is no text branch and so no word-embedding table.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import MEFAConfig


def memory_average(history: torch.Tensor | None, current: torch.Tensor) -> torch.Tensor:
    """history (Z', N, C) previous frames (Z' may be 0) or None, current (N, C) → (N, C)."""
    if history is None or history.shape[0] == 0:
        return current
    return history.float().mean(dim=0).to(current.dtype)


def clip_memory_average(feats: torch.Tensor, z: int,
                        valid: torch.Tensor | None = None) -> torch.Tensor:
    """feats (B, T, N, C) consecutive frames → B_avg (B, T, N, C) with the rule above.

    valid (B, T) bool marks real frames when clips are left-padded to a common T: padding
    never enters a bank (each clip's bank starts empty at its first real frame)."""
    B, T, N, C = feats.shape
    f32 = feats.float()                     # running sums in fp32 even for a bf16 model
    if valid is None:
        valid = torch.ones(B, T, dtype=torch.bool, device=feats.device)
    w = valid.to(torch.float32)                                         # (B, T)
    f32 = f32 * w[:, :, None, None]
    csum = torch.cumsum(f32, dim=1)                                     # (B, T, N, C)
    csum = torch.cat([f32.new_zeros(B, 1, N, C), csum], dim=1)          # csum[t] = Σ_{<t}
    ccount = torch.cat([w.new_zeros(B, 1), torch.cumsum(w, dim=1)], dim=1)   # (B, T+1)
    t = torch.arange(T, device=feats.device)
    lo = (t - z).clamp(min=0)
    count = ccount[:, t] - ccount[:, lo]                                # (B, T) frames in the bank
    window_sum = csum[:, t] - csum[:, lo]                               # (B, T, N, C)
    avg = (window_sum / count.clamp(min=1)[:, :, None, None]).to(feats.dtype)
    return torch.where((count == 0)[:, :, None, None], feats, avg)


class QFormerLayer(nn.Module):
    """BERT post-LN layer: self-attn over queries, optional cross-attn, FFN."""

    def __init__(self, cfg: MEFAConfig, kv_dim: int, cross: bool):
        super().__init__()
        h, eps = cfg.qformer_hidden, cfg.norm_eps
        self.n_heads = cfg.qformer_heads
        self.self_qkv = nn.Linear(h, 3 * h)
        self.self_out = nn.Linear(h, h)
        self.self_norm = nn.LayerNorm(h, eps=eps)
        self.cross = cross
        if cross:
            self.cross_q = nn.Linear(h, h)
            self.cross_kv = nn.Linear(kv_dim, 2 * h)    # encoder width → Q-Former width
            self.cross_out = nn.Linear(h, h)
            self.cross_norm = nn.LayerNorm(h, eps=eps)
        self.ffn_in = nn.Linear(h, cfg.qformer_ffn_dim)
        self.ffn_out = nn.Linear(cfg.qformer_ffn_dim, h)
        self.ffn_norm = nn.LayerNorm(h, eps=eps)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        B, L, H = x.shape
        return x.view(B, L, self.n_heads, H // self.n_heads).transpose(1, 2)  # (B, nh, L, d)

    def forward(self, q: torch.Tensor, q_valid: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        """q (B, K, h) queries, q_valid (B, K) bool, kv (B, N, C) → (B, K, h)."""
        B, K, H = q.shape
        a, b, c = self.self_qkv(q).chunk(3, dim=-1)
        mask = q_valid[:, None, None, :]                                # padded keys masked
        o = F.scaled_dot_product_attention(self._heads(a), self._heads(b), self._heads(c),
                                           attn_mask=mask)
        q = self.self_norm(q + self.self_out(o.transpose(1, 2).reshape(B, K, H)))
        if self.cross:
            k, v = self.cross_kv(kv).chunk(2, dim=-1)
            o = F.scaled_dot_product_attention(self._heads(self.cross_q(q)), self._heads(k),
                                               self._heads(v))
            q = self.cross_norm(q + self.cross_out(o.transpose(1, 2).reshape(B, K, H)))
        return self.ffn_norm(q + self.ffn_out(F.gelu(self.ffn_in(q))))


class MEFA(nn.Module):
    def __init__(self, cfg: MEFAConfig, n_tokens: int, dim: int, lm_hidden: int):
        super().__init__()
        self.cfg = cfg
        # eq. 6: TE = MLP([F; B_avg])
        self.temporal = nn.Sequential(nn.Linear(2 * dim, cfg.te_hidden), nn.GELU(),
                                      nn.Linear(cfg.te_hidden, dim))
        h = cfg.qformer_hidden
        self.query_proj = nn.Linear(dim, h)
        # the kept token's original slot (which BEV cell / query it came from) as an embedding
        self.query_pos = nn.Embedding(n_tokens, h)
        self.query_norm = nn.LayerNorm(h, eps=cfg.norm_eps)
        self.layers = nn.ModuleList(
            QFormerLayer(cfg, dim, cross=(i % cfg.cross_attention_freq == 0))
            for i in range(cfg.qformer_layers))
        self.lm_proj = nn.Linear(h, lm_hidden)

    def forward(self, feats: torch.Tensor, mem_avg: torch.Tensor, idx: torch.Tensor,
                valid: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """feats, mem_avg (B, N, C); idx/valid (B, K) kept tokens; mask (B, N) optional
        straight-through keep mask (training) → F^v (B, K, H_lm); padded slots are garbage."""
        # w/o MEFA (cfg.enabled False): no memory bank, no temporal encoding — the queries
        # cross-attend the current frame's F alone, as a plain Q-Former would
        kv = feats + self.temporal(torch.cat([feats, mem_avg], dim=-1)) \
            if self.cfg.enabled else feats                              # (B, N, C)
        kept = feats.gather(1, idx[..., None].expand(-1, -1, feats.shape[-1]))  # (B, K, C)
        if mask is not None:
            # value 1 at kept slots; carries the straight-through gradient to the scorer
            kept = kept * mask.gather(1, idx)[..., None].to(kept.dtype)
        q = self.query_norm(self.query_proj(kept) + self.query_pos(idx))
        for layer in self.layers:
            q = layer(q, valid, kv)
        return self.lm_proj(q)
