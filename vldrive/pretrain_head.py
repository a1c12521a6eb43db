"""Encoder pre-training head (training only; never in a serving checkpoint).

LMDrive's encoder arrives pre-trained on perception and waypoint tasks and stays frozen while
the language model trains. There are no such weights here, so the default model's encoder is
pre-trained first, per frame, on the task the whole model later solves: the expert's waypoints —
conditioned on the navigation command in force (the instruction id), because one frame at a
junction does not say which way to go. The head reads the encoder's learned query tokens (the
traffic-light query and the waypoint queries, which attend to the whole BEV) plus the mean of
the BEV tokens; the encoder must therefore carry everything a command-conditioned planner
needs, which is what the connector and the LM read afterwards.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import VLDriveConfig
from .instructions import INSTRUCTIONS


class CommandWaypointHead(nn.Module):
    def __init__(self, cfg: VLDriveConfig, hidden: int = 512):
        super().__init__()
        e = cfg.encoder
        self.n_queries = 1 + e.num_waypoint_queries
        self.k = cfg.heads.num_waypoints
        d = e.d_model
        self.command = nn.Embedding(len(INSTRUCTIONS) + 1, d)         # index 0: no instruction
        self.mlp = nn.Sequential(nn.Linear((self.n_queries + 2) * d, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 2 * self.k))

    def forward(self, feats: torch.Tensor, instruction_id: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C) encoder output, instruction_id (B,) in [−1, 65) → (B, K, 2)."""
        B = feats.shape[0]
        queries = feats[:, -self.n_queries:].reshape(B, -1)           # (B, Q·C)
        bev = feats[:, :-self.n_queries].mean(1)                        # (B, C)
        cmd = self.command(instruction_id.clamp(min=-1) + 1)            # (B, C)
        x = torch.cat([queries, bev, cmd.to(feats.dtype)], dim=-1)
        return self.mlp(x).view(B, self.k, 2)
