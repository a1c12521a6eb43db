"""Per-session LM caches in fixed-capacity buffers written in place (plain tensors, no nn.Module).

Both caches keep K and V of every layer in ONE tensor ``buf`` of shape
(n_layers, 2, nkv, capacity, d) — index 0 of dim 1 is K, 1 is V — at the head width d.

TextKV: text keys stored UNROTATED (a visual query scores them with plain q·k; a text query of a
later notice rotates them on demand). Segments are appended in place after the earlier ones;
the capacity is the LM's ``max_text_tokens``. Segment boundaries are kept so notices can be
dropped again (`truncate`).

VisualKV: visual keys stored ROTATED (R(k) at their visual position), in a ring buffer of
``(frame_window - 1) * tokens_per_frame`` rows: the most a query's window can hold besides the
query's own frame, so it never reallocates. A frame is written where the live region ends (mod
capacity); evicting the oldest frame just moves the start. A visual query attends to the live
tokens as a SET (each key carries its own rotation, the softmax does not care about order), so
the ring's wrap-around needs no compaction.

StepKV: the K/V of one batched step — every session's text and visual keys copied once per step
(all layers in one copy per cache) into a padded batch tensor with room for the new frame, which
each layer writes into it. Nothing in a session's state is touched until `VisualKV.commit`.

Buffers are allocated (once per session and cache, zeroed) outside inference mode, so they can be
written in place whether or not the caller runs under `torch.inference_mode()`.
"""
from __future__ import annotations

from collections import deque

import torch


def _empty(shape, dtype, device) -> torch.Tensor:
    # zeroed, not torch.empty: the rows past the live region are never read, but a session's
    # state is then a deterministic function of its inputs, bit for bit (tests compare it)
    with torch.inference_mode(False):
        return torch.zeros(shape, dtype=dtype, device=device)


class TextKV:
    def __init__(self, n_layers: int, capacity: int):
        self.n_layers = n_layers
        self.capacity = capacity
        self.buf: torch.Tensor | None = None      # (n_layers, 2, nkv, capacity, d), K unrotated
        self.segment_lengths: list[int] = []
        self.segment_arrivals: list[int] = []

    @property
    def length(self) -> int:
        return sum(self.segment_lengths)

    def past(self):
        """(K, V) of the text so far, each (n_layers, nkv, Lt, d) (views); ([], []) if none."""
        if self.buf is None:
            return [], []
        lt = self.length
        return self.buf[:, 0, :, :lt], self.buf[:, 1, :, :lt]

    def write_segment(self, new_k: list[torch.Tensor], new_v: list[torch.Tensor], arrival: int,
                      replace: bool = False) -> None:
        """Append one segment (per layer K unrotated / V, each (nkv, n, d)); replace=True makes
        it the only segment (a new instruction)."""
        base = 0 if replace else self.length
        n = new_k[0].shape[1]
        if base + n > self.capacity:
            raise ValueError(f"text: {base + n} tokens exceed the cache capacity {self.capacity}")
        if n:
            k = torch.stack(new_k)                 # (n_layers, nkv, n, d)
            if self.buf is None:
                self.buf = _empty((self.n_layers, 2, k.shape[1], self.capacity, k.shape[-1]),
                                  k.dtype, k.device)
            self.buf[:, 0, :, base:base + n] = k
            self.buf[:, 1, :, base:base + n] = torch.stack(new_v)
        if replace:
            self.segment_lengths, self.segment_arrivals = [n], [arrival]
        else:
            self.segment_lengths = self.segment_lengths + [n]
            self.segment_arrivals = self.segment_arrivals + [arrival]

    def truncate(self, n_segments: int) -> None:
        """Keep only the first n_segments (e.g. drop notices, keep the instruction)."""
        self.segment_lengths = self.segment_lengths[:n_segments]
        self.segment_arrivals = self.segment_arrivals[:n_segments]

    def copy_to(self, dst: torch.Tensor) -> None:
        """dst (n_layers, 2, nkv, ≥Lt, d): its first Lt rows ← the text K/V."""
        lt = self.length
        if lt:
            dst[:, :, :, :lt] = self.buf[:, :, :, :lt]

    def nbytes(self) -> int:
        return 0 if self.buf is None else self.buf.numel() * self.buf.element_size()

    def clone(self) -> "TextKV":
        out = TextKV(self.n_layers, self.capacity)
        if self.buf is not None:
            with torch.inference_mode(False):
                out.buf = self.buf.clone()
        out.segment_lengths = list(self.segment_lengths)
        out.segment_arrivals = list(self.segment_arrivals)
        return out


class VisualKV:
    def __init__(self, n_layers: int, max_frames: int, tokens_per_frame: int):
        self.n_layers = n_layers
        self.max_frames = max_frames                 # cached frames (frame_window - 1)
        self.tokens_per_frame = tokens_per_frame
        self.capacity = max_frames * tokens_per_frame
        self.buf: torch.Tensor | None = None         # (n_layers, 2, nkv, capacity, d), K rotated
        self.start = 0                               # ring index of the oldest live token
        self.frame_lengths: deque[int] = deque()
        self._n_tokens = 0
        self.next_pos = 0                            # visual RoPE position of the next token

    @property
    def n_frames(self) -> int:
        return len(self.frame_lengths)

    @property
    def n_tokens(self) -> int:
        return self._n_tokens

    def nbytes(self) -> int:
        return 0 if self.buf is None else self.buf.numel() * self.buf.element_size()

    def _pieces(self, start: int, n: int):
        """Ring ranges covering n rows from `start`: [(ring_lo, ring_hi, out_lo), ...]."""
        cap = self.capacity
        first = min(n, cap - start)
        out = [(start, start + first, 0)] if first else []
        if n > first:
            out.append((0, n - first, first))
        return out

    def copy_live_to(self, dst: torch.Tensor) -> None:
        """dst (n_layers, 2, nkv, ≥n_tokens, d): its first n_tokens rows ← the live K/V (in
        ring order from the oldest; attention treats them as a set)."""
        for lo, hi, o in self._pieces(self.start, self._n_tokens):
            dst[:, :, :, o:o + hi - lo] = self.buf[:, :, :, lo:hi]

    def check_room(self, n: int) -> None:
        """Raise (before anything is committed) if a frame of n tokens could overflow."""
        if n > self.tokens_per_frame:
            raise ValueError(f"visual cache: a frame of {n} tokens exceeds the "
                             f"{self.tokens_per_frame} tokens per frame it was sized for")

    # -- mutation (only called when a step commits)
    def commit(self, new: torch.Tensor) -> int:
        """Add one frame, new (n_layers, 2, nkv, n, d) with K rotated, evicting the oldest
        frames first so that at most max_frames remain; returns the frames evicted (a window
        of one LM frame caches nothing: the new frame counts as evicted at once)."""
        n = new.shape[3]
        self.next_pos += n
        if self.max_frames == 0:
            dropped = len(self.frame_lengths) + 1
            self.frame_lengths.clear()
            self.start = self._n_tokens = 0
            return dropped
        dropped = 0
        while len(self.frame_lengths) >= self.max_frames:
            m = self.frame_lengths.popleft()
            self.start = (self.start + m) % self.capacity
            self._n_tokens -= m
            dropped += 1
        if self._n_tokens == 0:
            self.start = 0
        if self.buf is None:
            self.buf = _empty((self.n_layers, 2, new.shape[2], self.capacity, new.shape[4]),
                              new.dtype, new.device)
        at = (self.start + self._n_tokens) % self.capacity
        for lo, hi, o in self._pieces(at, n):
            self.buf[:, :, :, lo:hi] = new[:, :, :, o:o + hi - lo]
        self.frame_lengths.append(n)
        self._n_tokens += n
        return dropped

    def clear(self) -> None:
        """Forget every frame (instruction change / end of instruction); positions restart."""
        self.start = self._n_tokens = self.next_pos = 0
        self.frame_lengths.clear()

    def clone(self) -> "VisualKV":
        out = VisualKV(self.n_layers, self.max_frames, self.tokens_per_frame)
        if self.buf is not None:
            with torch.inference_mode(False):
                out.buf = self.buf.clone()
        out.start, out._n_tokens, out.next_pos = self.start, self._n_tokens, self.next_pos
        out.frame_lengths = deque(self.frame_lengths)
        return out


class StepKV:
    """K/V for one batched visual step over B sessions, laid out for ONE fused SDPA call per
    layer (the 2d trick, measured faster than width-d matmuls + an explicit softmax at every
    batch size and model tried, see bench/results/lm_step.md): rows 2d wide, per session b

        text keys     rows [0, Lt_b)                 K = [k | 0]      V = [v | 0]
        cached vision rows [lt, lt + Lv_b)           K = [0 | R(k)]   V = [v | 0]
        new frame     rows [new_at, new_at + n_b)    K = [0 | R(k)]   V = [v | 0]

    where lt, lv, nmax are the maxima over the batch and S = lt + lv + nmax; the queries are
    [q | R(q)], so one softmax covers plain text scores and rotated visual scores. Padding and
    the zero halves stay zero. The sessions' caches (width d) are copied in once per group of
    layers (all layers at once unless that would exceed `max_bytes`); each layer writes its new
    frame's K/V (`put_new`), which are also kept at width d for the commit (`new_rows`).
    """

    def __init__(self, texts: list[TextKV], viss: list[VisualKV], lengths: list[int],
                 n_layers: int, n_kv: int, head_dim: int, dtype, device,
                 max_bytes: int = 64 << 20):
        B = len(lengths)
        self.texts, self.viss, self.lengths = texts, viss, list(lengths)
        self.text_len = [t.length for t in texts]
        self.vis_len = [v.n_tokens for v in viss]
        self.lt, self.lv, self.nmax = max(self.text_len), max(self.vis_len), max(lengths)
        self.new_at = self.lt + self.lv
        self.S = self.new_at + self.nmax
        self.n_layers, self.d = n_layers, head_dim
        per_layer = 2 * B * n_kv * self.S * 2 * head_dim * torch.empty((), dtype=dtype).element_size()
        self.group = max(1, min(n_layers, max_bytes // max(per_layer, 1)))
        self.buf = torch.zeros((self.group, 2, B, n_kv, self.S, 2 * head_dim), dtype=dtype,
                               device=device)
        self._loaded = -1
        self.new: list[torch.Tensor | None] = [None] * n_layers   # per layer (2, T, nkv, d)

    def layer(self, li: int) -> torch.Tensor:
        """(2, B, nkv, S, 2d): K and V rows of layer li (its group loaded on first use)."""
        g0 = li - li % self.group
        if self._loaded != g0:
            self._load(g0)
        return self.buf[li - g0]

    def _load(self, g0: int) -> None:
        g1 = min(g0 + self.group, self.n_layers)
        m, d, lt = g1 - g0, self.d, self.lt
        buf = self.buf[:m]
        for b, (t, v) in enumerate(zip(self.texts, self.viss)):
            n = self.text_len[b]
            if n:
                buf[:, 0, b, :, :n, :d] = t.buf[g0:g1, 0, :, :n]
                buf[:, 1, b, :, :n, :d] = t.buf[g0:g1, 1, :, :n]
            for lo, hi, o in v._pieces(v.start, self.vis_len[b]):
                buf[:, 0, b, :, lt + o:lt + o + hi - lo, d:] = v.buf[g0:g1, 0, :, lo:hi]
                buf[:, 1, b, :, lt + o:lt + o + hi - lo, :d] = v.buf[g0:g1, 1, :, lo:hi]
        self._loaded = g0

    def put_new(self, li: int, rows: torch.Tensor, kv_new: torch.Tensor) -> None:
        """kv_new (2T, nkv, d) = [R(k); v] of the packed new tokens → layer li's rows (`rows`:
        their indices in `layer(li)` viewed as (-1, d), see LiteLM.step_visual)."""
        self.layer(li).view(-1, self.d).index_copy_(0, rows, kv_new.view(-1, self.d))
        self.new[li] = kv_new

    def new_rows(self, b: int) -> torch.Tensor:
        """Session b's new frame, (n_layers, 2, nkv, n_b, d), K rotated (after the step ran)."""
        if not hasattr(self, "_new_all"):
            L, T = self.n_layers, self.new[0].shape[0] // 2
            self._new_all = torch.stack(self.new).view(L, 2, T, *self.new[0].shape[1:])
        off = sum(self.lengths[:b])
        return self._new_all[:, :, off:off + self.lengths[b]].transpose(2, 3)
