"""Training objective: L = L1(waypoints) + 0.2·CE(end) + λ1·L_prun + λ2·L_rec.

CE(end) weights the positive class by ``loss.end_pos_weight`` (rare: an instruction ends once).

L_prun = (R − mean_j M_j)², averaged over frames (eq. loss_prun).
L_rec  = Σ_j (1 − M_j)·‖F_j − F̂_j‖² / (N·C), averaged over frames: the paper's sum over pruned
tokens, normalised by the token and channel counts so its scale does not depend on N or C.
Only LM frames carry waypoint/end targets; every frame carries the connector losses (every
connected frame, when the connector ran on the LM frames only: ``ClipOutput.connected``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .config import VLDriveConfig
from .model import ClipOutput


@dataclass
class LossTerms:
    total: torch.Tensor
    waypoint: torch.Tensor
    end: torch.Tensor
    prun: torch.Tensor
    rec: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("total", "waypoint", "end", "prun",
                                                                  "rec")}


def vldrive_loss(out: ClipOutput, waypoints: torch.Tensor, end_labels: torch.Tensor,
                 cfg: VLDriveConfig, frame_valid: torch.Tensor | None = None,
                 frame_weight: torch.Tensor | None = None) -> LossTerms:
    """waypoints (B, T, K, 2) targets in the model frame; end_labels (B, T) long in {0, 1};
    frame_valid (B, T) bool marks real (non-padding) frames (default all); frame_weight
    (B, T) float > 0 weights each frame's waypoint L1 (normalised by the weights' sum, so the
    scale stays an L1's; default all 1)."""
    lw = cfg.loss
    B, T = end_labels.shape
    if frame_valid is None:
        frame_valid = torch.ones(B, T, dtype=torch.bool, device=end_labels.device)
    sup = out.lm_frames & frame_valid                                   # (B, T)
    nsup = sup.sum().clamp(min=1)
    l1 = (out.waypoints.float() - waypoints.float()).abs().mean(dim=(-1, -2))   # (B, T)
    if frame_weight is None:
        wp_loss = (l1 * sup).sum() / nsup
    else:
        fw = frame_weight.float() * sup                                 # (B, T)
        wp_loss = (l1 * fw).sum() / fw.sum().clamp(min=1e-6)
    ce = F.cross_entropy(out.end_logits.float().reshape(-1, 2), end_labels.reshape(-1),
                         reduction="none").reshape(B, T)
    # class weighting: a positive frame counts end_pos_weight times (normalised by the
    # weighted count, as cross_entropy's own `weight` does, so the scale stays that of a CE)
    w = torch.where(end_labels > 0, lw.end_pos_weight, 1.0) * sup
    end_loss = (ce * w).sum() / w.sum().clamp(min=1e-6)

    if out.connected is not None:      # connector terms only where the connector ran
        frame_valid = frame_valid & out.connected
    nval = frame_valid.sum().clamp(min=1)
    keep = out.keep.float()                                             # (B, T, N)
    prun = ((cfg.pruning.keep_ratio - keep.mean(-1)) ** 2 * frame_valid).sum() / nval \
        if cfg.pruning.enabled else keep.new_zeros(())                  # w/o CCDP: no L_prun
    if out.reconstruction is not None:
        err = (out.feats.float() - out.reconstruction.float()).pow(2).mean(-1)  # (B, T, N)
        rec = ((1.0 - keep) * err).mean(-1)                            # (B, T)
        rec = (rec * frame_valid).sum() / nval
    else:
        rec = keep.new_zeros(())
    total = (lw.waypoint_weight * wp_loss + lw.end_weight * end_loss + lw.prun_weight * prun
             + lw.rec_weight * rec)
    return LossTerms(total, wp_loss, end_loss, prun, rec)
