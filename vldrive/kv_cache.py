"""Per-session LM caches (plain tensors, no nn.Module state).

TextKV: per layer, keys stored as ``[k | 0]`` (nkv, Lt, 2d) so a visual query ``[q | R(q)]``
scores them WITHOUT RoPE; the unrotated k is the first half (text queries of a later notice
rotate it on demand). Segment boundaries are kept so a notice can be dropped again.

VisualKV: per layer, keys stored as ``[0 | R(k)]`` (nkv, cap, 2d) in a growing buffer with a
live region [start, end). Appending writes past `end`; evicting the oldest frame moves `start`.
The buffer is compacted when the dead prefix dominates, so the cost is amortised O(new rows).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import torch


@dataclass
class TextKV:
    k2: list[torch.Tensor] = field(default_factory=list)   # per layer (nkv, Lt, 2d) [k | 0]
    v: list[torch.Tensor] = field(default_factory=list)    # per layer (nkv, Lt, 2d) [v | 0]
    segment_lengths: list[int] = field(default_factory=list)
    segment_arrivals: list[int] = field(default_factory=list)

    @property
    def length(self) -> int:
        return sum(self.segment_lengths)

    def raw_k(self) -> list[torch.Tensor]:
        d = self.k2[0].shape[-1] // 2 if self.k2 else 0
        return [k[..., :d] for k in self.k2]

    def raw_v(self) -> list[torch.Tensor]:
        d = self.v[0].shape[-1] // 2 if self.v else 0
        return [v[..., :d] for v in self.v]

    def appended(self, new_k: list[torch.Tensor], new_v: list[torch.Tensor],
                 arrival: int) -> "TextKV":
        """A new TextKV with one more segment (new_k unrotated, new_v, each (nkv, n, d));
        self unchanged."""
        n = new_k[0].shape[1] if new_k else 0
        k2 = [torch.cat([k, torch.zeros_like(k)], dim=-1) for k in new_k]
        v = [torch.cat([t, torch.zeros_like(t)], dim=-1) for t in new_v]
        if self.k2:
            k2 = [torch.cat([a, b], dim=1) for a, b in zip(self.k2, k2)]
            v = [torch.cat([a, b], dim=1) for a, b in zip(self.v, v)]
        return TextKV(k2, v, self.segment_lengths + [n], self.segment_arrivals + [arrival])

    def truncated(self, n_segments: int) -> "TextKV":
        """Keep only the first n_segments (e.g. drop notices, keep the instruction)."""
        keep = sum(self.segment_lengths[:n_segments])
        return TextKV([k[:, :keep] for k in self.k2], [v[:, :keep] for v in self.v],
                      self.segment_lengths[:n_segments], self.segment_arrivals[:n_segments])

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.k2 + self.v)


class VisualKV:
    def __init__(self, n_layers: int):
        self.n_layers = n_layers
        self.k2: list[torch.Tensor] | None = None   # per layer (nkv, cap, 2d)
        self.v: list[torch.Tensor] | None = None    # per layer (nkv, cap, 2d) = [v | 0]
        self.start = 0
        self.end = 0
        self.frame_lengths: deque[int] = deque()
        self.next_pos = 0                           # visual RoPE position of the next token

    # -- views used by attention
    def live(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if self.k2 is None:
            return [], []
        return ([k[:, self.start:self.end] for k in self.k2],
                [v[:, self.start:self.end] for v in self.v])

    @property
    def n_frames(self) -> int:
        return len(self.frame_lengths)

    @property
    def n_tokens(self) -> int:
        return self.end - self.start

    def nbytes(self) -> int:
        if self.k2 is None:
            return 0
        return sum(t.numel() * t.element_size() for t in self.k2 + self.v)

    # -- mutation (only called when a step commits)
    def append(self, new_k2: list[torch.Tensor], new_v: list[torch.Tensor]) -> None:
        n = new_k2[0].shape[1]
        if self.k2 is None:
            cap = max(4 * n, 64)
            self.k2 = [k.new_zeros(k.shape[0], cap, k.shape[2]) for k in new_k2]
            self.v = [v.new_zeros(v.shape[0], cap, v.shape[2]) for v in new_v]
        if self.end + n > self.k2[0].shape[1]:
            self._make_room(n)
        for li in range(self.n_layers):
            self.k2[li][:, self.end:self.end + n] = new_k2[li]
            self.v[li][:, self.end:self.end + n] = new_v[li]
        self.end += n
        self.frame_lengths.append(n)
        self.next_pos += n

    def evict_to(self, max_frames: int) -> int:
        """Drop the oldest frames until at most max_frames remain; returns frames evicted."""
        dropped = 0
        while len(self.frame_lengths) > max_frames:
            self.start += self.frame_lengths.popleft()
            dropped += 1
        if self.start == self.end:
            self.start = self.end = 0
        return dropped

    def _make_room(self, n: int) -> None:
        live = self.end - self.start
        cap = self.k2[0].shape[1]
        if live + n <= cap // 2:
            # compact in place: the dead prefix is at least half the buffer
            for li in range(self.n_layers):
                self.k2[li][:, :live] = self.k2[li][:, self.start:self.end].clone()
                self.v[li][:, :live] = self.v[li][:, self.start:self.end].clone()
        else:
            new_cap = max(2 * (live + n), 64)
            k2 = [k.new_zeros(k.shape[0], new_cap, k.shape[2]) for k in self.k2]
            v = [t.new_zeros(t.shape[0], new_cap, t.shape[2]) for t in self.v]
            for li in range(self.n_layers):
                k2[li][:, :live] = self.k2[li][:, self.start:self.end]
                v[li][:, :live] = self.v[li][:, self.start:self.end]
            self.k2, self.v = k2, v
        self.start, self.end = 0, live

    def clear(self) -> None:
        """Forget every frame (instruction change / end of instruction); positions restart."""
        self.k2 = self.v = None
        self.start = self.end = self.next_pos = 0
        self.frame_lengths.clear()

    def clone(self) -> "VisualKV":
        out = VisualKV(self.n_layers)
        if self.k2 is not None:
            out.k2 = [k.clone() for k in self.k2]
            out.v = [v.clone() for v in self.v]
        out.start, out.end, out.next_pos = self.start, self.end, self.next_pos
        out.frame_lengths = deque(self.frame_lengths)
        return out
