"""Per-session model state: everything a vehicle's next step depends on, outside nn.Modules.

A step never mutates a state until it has computed everything (see VLDrive.step), so a failed
or rejected step leaves the session exactly as it was.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import torch

from .kv_cache import TextKV, VisualKV


@dataclass
class SessionState:
    n_layers: int
    memory_frames: int                       # Z
    frame_window: int                        # LM frames visible to a query, incl. its own
    lm_frame_stride: int
    memory: deque = field(default_factory=deque)        # previous ≤ Z encoder features (N, C)
    text: TextKV = field(default_factory=TextKV)
    vis: VisualKV | None = None
    text_ids: list[list[int]] = field(default_factory=list)   # token ids per text segment
    frames_seen: int = 0                      # sensor frames stepped in this session
    frames_since_reset: int = 0               # since the visual cache was last cleared

    def __post_init__(self):
        if self.vis is None:
            self.vis = VisualKV(self.n_layers)

    @property
    def commits_next(self) -> bool:
        """The next frame enters the LM cache (stride frames; always the first after a reset)."""
        return self.frames_since_reset % self.lm_frame_stride == 0

    def nbytes(self) -> int:
        mem = sum(t.numel() * t.element_size() for t in self.memory)
        return mem + self.text.nbytes() + self.vis.nbytes()

    def clone(self) -> "SessionState":
        """Deep copy (tensors cloned) — used by tests and by callers wanting a snapshot."""
        s = SessionState(self.n_layers, self.memory_frames, self.frame_window,
                         self.lm_frame_stride)
        s.memory = deque(t.clone() for t in self.memory)
        s.text = TextKV([k.clone() for k in self.text.k2], [v.clone() for v in self.text.v],
                        list(self.text.segment_lengths), list(self.text.segment_arrivals))
        s.vis = self.vis.clone()
        s.text_ids = [list(x) for x in self.text_ids]
        s.frames_seen, s.frames_since_reset = self.frames_seen, self.frames_since_reset
        return s
