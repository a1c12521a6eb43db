"""Encoder pre-training head (training only; never in a serving checkpoint).

LMDrive's encoder arrives pre-trained on perception and waypoint tasks and stays frozen while
the language model trains. There are no such weights here, so the default model's encoder is
pre-trained first, per frame, on the task the whole model later solves: the expert's waypoints —
conditioned on the navigation command in force (the instruction id), because one frame at a
junction does not say which way to go. The head reads every output token, flattened, so that
*where* something is in the BEV grid survives (the first version read the learned queries plus
the mean of the BEV tokens, and never learned where the car stood in its lane), plus the
command; the encoder must therefore carry everything a command-conditioned planner needs, which
is what the connector and the LM read afterwards.

A second, command-free output reads the same tokens and predicts the ego's pose against the
route (lateral offset in m, heading error in rad; ``vldrive collect`` records both). The first
shipped model ignored its pose entirely: offsetting the ego by ±2 m or turning it by ±0.4 rad
did not move its waypoints, so it drifted out of its lane after every turn. Supervising the
pose makes the encoder's tokens carry it, so the LM stage can learn the recovery that the
waypoint targets ask for.
"""
from __future__ import annotations

import torch
from torch import nn

from vldrive.config import VLDriveConfig
from wire.instructions import INSTRUCTIONS


class InstructionHead(nn.Module):
    """LM-stage auxiliary head (training only): the navigation instruction in force (its id,
    wire.instructions) read back from each LM frame's last hidden state — the state the
    waypoint head reads.

    Why: measured open loop (bench/instruction_probe.py), the LM stage alone learns the turn
    at an intersection from the instruction (swapping "left" for "right" moves the last
    waypoint by up to 12 m) but not the roundabout's ordinal (swapping "first exit" for
    "third" moves it 0.1 m on average): only the few frames before the first exit need the
    ordinal, everything after it is told by the frames themselves. Predicting the instruction
    at every frame makes the frame's state carry what the text says (through DDIA's
    vision → text attention), so the waypoint head has it where it is needed."""

    def __init__(self, hidden: int):
        super().__init__()
        self.proj = nn.Linear(hidden, len(INSTRUCTIONS))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h (..., H) → logits (..., len(INSTRUCTIONS))."""
        return self.proj(h)


class CommandWaypointHead(nn.Module):
    def __init__(self, cfg: VLDriveConfig, hidden: int = 512):
        super().__init__()
        e = cfg.encoder
        self.n_tokens = e.n_tokens
        self.k = cfg.heads.num_waypoints
        d = e.d_model
        self.command = nn.Embedding(len(INSTRUCTIONS) + 1, d)         # index 0: no instruction
        self.mlp = nn.Sequential(nn.Linear((self.n_tokens + 1) * d, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 2 * self.k))
        self.lane = nn.Sequential(nn.Linear(self.n_tokens * d, 256), nn.ReLU(),
                                  nn.Linear(256, 2))

    def forward(self, feats: torch.Tensor, instruction_id: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C) encoder output, instruction_id (B,) in [−1, 65) → (B, K, 2)."""
        B = feats.shape[0]
        cmd = self.command(instruction_id.clamp(min=-1) + 1)            # (B, C)
        x = torch.cat([feats.reshape(B, -1), cmd.to(feats.dtype)], dim=-1)   # (B, (N+1)·C)
        return self.mlp(x).view(B, self.k, 2)

    def lane_pose(self, feats: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C) → (B, 2): [lateral offset (m), heading error (rad)], no command."""
        return self.lane(feats.reshape(feats.shape[0], -1))
