"""CCDP: cycle-consistent dynamic visual pruning.

Token sparsification (paper eqs. 1-4): a DynamicViT-style scorer predicts keep/drop
log-probabilities from local features and their global mean. Training samples a hard
Gumbel-Softmax mask with the straight-through gradient; inference keeps tokens whose
P(keep) > P(drop), deterministically. Both paths enforce a minimum kept count so a frame
never vanishes; the kept count varies per frame, so batches downstream are ragged.

Token reconstruction (training only, paper eq. 8): MLP(F^v) is put back into the frame's original
features F at the kept positions, the keep mask selects between that and a learnable
per-position embedding (MAE-style) — so the mask's gradient carries each token's content — and a
4-layer transformer predicts the original features; L_rec is taken over the pruned tokens
(see losses.py).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import PruningConfig


class TokenScorer(nn.Module):
    """F (B, N, C) → log-probabilities (B, N, 2); column 1 = keep."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        # eq. 1: L = MLP(F) ∈ R^{N × C/2}
        self.local_mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, half), nn.GELU())
        # eq. 3: S = Softmax(MLP([G; L])) ∈ R^{N × 2}
        self.score_mlp = nn.Sequential(nn.Linear(2 * half, half), nn.GELU(),
                                       nn.Linear(half, half // 2), nn.GELU(),
                                       nn.Linear(half // 2, 2))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        local = self.local_mlp(feats)                               # (B, N, C/2)
        glob = local.mean(dim=1, keepdim=True).expand_as(local)     # eq. 2, broadcast (B, N, C/2)
        return F.log_softmax(self.score_mlp(torch.cat([glob, local], dim=-1)).float(), dim=-1)


def keep_mask(log_probs: torch.Tensor, min_keep: int, *, tau: float = 1.0,
              sample: bool = False) -> torch.Tensor:
    """log_probs (B, N, 2) → mask M (B, N) float with values exactly 0/1.

    sample=False (inference): keep where P(keep) > P(drop); no gradient.
    sample=True (training): hard Gumbel-Softmax (eq. 4) with the straight-through estimator:
    the forward value is the hard 0/1 decision, the gradient that of the soft sample.
    Either way, if fewer than `min_keep` tokens are kept, the highest-scoring ones are added.
    """
    if sample:
        gumbel = -torch.empty_like(log_probs).exponential_().log()
        soft = torch.softmax((log_probs + gumbel) / tau, dim=-1)[..., 1]   # (B, N)
        score = soft
        hard = soft > 0.5
    else:
        score = log_probs[..., 1]
        hard = log_probs[..., 1] > log_probs[..., 0]
    k = min(min_keep, score.shape[-1])
    top = torch.zeros_like(hard)
    top.scatter_(-1, score.detach().topk(k, dim=-1).indices, True)
    # a frame keeping fewer than min_keep tokens keeps its top-min_keep instead
    short = hard.sum(-1, keepdim=True) < k
    hard = torch.where(short, hard | top, hard)
    hard = hard.to(log_probs.dtype)
    if sample:
        return hard + (soft - soft.detach())   # straight-through; value exactly 0/1
    return hard


def pack_kept(mask: torch.Tensor):
    """mask (B, N) 0/1 → idx (B, Kmax) long, valid (B, Kmax) bool, counts list[int].

    Kept tokens stay in their original order; padding slots point at token 0 and are invalid.
    """
    hard = mask.detach() > 0.5
    counts = hard.sum(-1)
    kmax = int(counts.max()) if counts.numel() else 0
    n = mask.shape[-1]
    # stable ordering: kept tokens first, in index order
    order_key = (~hard).to(torch.int64) * n + torch.arange(n, device=mask.device)
    idx = order_key.argsort(dim=-1)[:, :kmax]                          # (B, Kmax)
    valid = torch.arange(kmax, device=mask.device)[None, :] < counts[:, None]
    idx = torch.where(valid, idx, torch.zeros_like(idx))
    return idx, valid, counts.tolist()


class TokenReconstructor(nn.Module):
    """Training-only branch: F^v (B, K, H_lm) at kept idx → reconstructed F̂ (B, N, C)."""

    def __init__(self, n_tokens: int, dim: int, lm_hidden: int, cfg: PruningConfig):
        super().__init__()
        # MLP aligning F^v's LM width to the encoder's C
        self.align = nn.Sequential(nn.Linear(lm_hidden, dim), nn.GELU(), nn.Linear(dim, dim))
        self.mask_embed = nn.Parameter(torch.zeros(n_tokens, dim))      # e, per position
        # kept tokens also need to know where they sit in the frame: a positional embedding
        self.pos_embed = nn.Parameter(torch.zeros(n_tokens, dim))
        nn.init.normal_(self.mask_embed, std=0.02)
        nn.init.normal_(self.pos_embed, std=0.02)
        layer = nn.TransformerEncoderLayer(dim, cfg.rec_heads, cfg.rec_ffn_dim, dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.rec_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, fv: torch.Tensor, idx: torch.Tensor, valid: torch.Tensor,
                mask: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """fv (B, K, H_lm) kept tokens after MEFA at idx / valid (B, K); mask (B, N) the keep
        decision M with its straight-through gradient; feats (B, N, C) the frame's original F.

        Eq. 8: F^rec = ⟨MLP(F^v), F⟩·M + e·(1 − M), where ⟨MLP(F^v), F⟩ is F with MLP(F^v)
        put in at the kept positions. The forward value is MLP(F^v) where kept and e where
        pruned; F matters through the gradient: ∂F^rec_j/∂M_j = ⟨·⟩_j − e_j, so for a pruned
        token the reconstruction loss's pull on its mask depends on its content F_j — how
        reconstruction steers pruning (without F it would be −e_j for every token alike).
        """
        B, N = mask.shape
        aligned = self.align(fv) * valid[..., None]                     # (B, K, C)
        placed = aligned.new_zeros(B, N, aligned.shape[-1])
        placed = placed.scatter_add(1, idx[..., None].expand_as(aligned), aligned)
        kept = mask.detach() > 0.5                                      # (B, N), as pack_kept
        merged = torch.where(kept[..., None], placed, feats.to(placed.dtype))  # ⟨MLP(F^v), F⟩
        m = mask[..., None].to(placed.dtype)                            # (B, N, 1), carries ST grad
        rec_in = merged * m + self.mask_embed * (1.0 - m) + self.pos_embed
        return self.out(self.norm(self.blocks(rec_in)))                 # (B, N, C)
