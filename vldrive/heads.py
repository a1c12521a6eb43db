"""LMDrive's heads, read at the last visual token of each frame (after the LM's final norm).

Waypoints: Linear(H,H) → ReLU → Linear(H, 2·K) = K points (x, y), 0.5 s apart, metres, in the
ego frame of LMDrive's model output: x to the right, forward is −y (the controller flips y).
End-of-instruction: Linear(H,H) → ReLU → Linear(H,2); softmax[1] is P(instruction completed).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from .config import HeadsConfig


class Heads(nn.Module):
    def __init__(self, hidden: int, cfg: HeadsConfig):
        super().__init__()
        self.num_waypoints = cfg.num_waypoints
        self.waypoints = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(),
                                       nn.Linear(hidden, 2 * cfg.num_waypoints))
        self.end = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, cfg.end_classes))

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h (..., H) → waypoints (..., K, 2), end logits (..., 2)."""
        wp = self.waypoints(h).unflatten(-1, (self.num_waypoints, 2))
        return wp, self.end(h)
