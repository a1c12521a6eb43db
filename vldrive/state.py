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
    text_capacity: int = 256                 # text tokens the text cache holds (max_text_tokens)
    tokens_per_frame: int = 128              # most visual tokens one frame can add (encoder's N)
    memory: deque = field(default_factory=deque)        # previous ≤ Z encoder features (N, C)
    text: TextKV | None = None
    vis: VisualKV | None = None
    text_ids: list[list[int]] = field(default_factory=list)   # token ids per text segment
    frames_seen: int = 0                      # sensor frames stepped in this session
    frames_since_reset: int = 0               # since the visual cache was last cleared

    def __post_init__(self):
        if self.text is None:
            self.text = TextKV(self.n_layers, self.text_capacity)
        if self.vis is None:
            # the newest frame is computed outside the cache: it holds window − 1 frames
            self.vis = VisualKV(self.n_layers, self.frame_window - 1, self.tokens_per_frame)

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
                         self.lm_frame_stride, self.text_capacity, self.tokens_per_frame,
                         text=self.text.clone(), vis=self.vis.clone())
        s.memory = deque(t.clone() for t in self.memory)
        s.text_ids = [list(x) for x in self.text_ids]
        s.frames_seen, s.frames_since_reset = self.frames_seen, self.frames_since_reset
        return s
