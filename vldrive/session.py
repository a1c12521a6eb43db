"""One vehicle's session in the model core: everything its next step depends on, in one object.

A :class:`DriveSession` holds the LM state (the text and visual K/V caches of
vldrive/kv_cache.py), the memory bank, the PID controller (vldrive/control.py), the texts (the
client's strings and their token ids), the window / stride and the frame counters. It is plain
data outside every ``nn.Module``: the model's weights are shared by all sessions, a session's
mutable state lives here only.

Only the model changes a session (``VLDrive.step`` / ``set_instruction`` / ``add_notice``), in
two phases: everything is computed first — a pending instruction or notice is prefilled into a
:class:`TextUpdate` the step reads instead of the session's own text cache — and only then
committed by the methods below, which cannot fail halfway. So a failed or rejected step leaves
its session (and its batch-mates) exactly as they were, texts included.

Text is validated once, by :func:`check_text`: the tokenizer's checks on the client's string,
the session's token budget and the model's vocabulary. What it returns (:class:`Text`) is
what the model's step takes; the step does not check it again.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import torch

from .control import Controller
from .errors import FieldError
from .kv_cache import TextKV, VisualKV

__all__ = ["Text", "EMPTY_TEXT", "check_text", "TextUpdate", "DriveSession"]


@dataclass(frozen=True)
class Text:
    """A validated text segment: the client's string ("" when token ids were given directly)
    and its token ids. Made by :func:`check_text`."""
    text: str
    ids: tuple[int, ...]


EMPTY_TEXT = Text("", ())         # a session opened without an instruction


def check_text(raw: Any, field: str, *, max_tokens: int, vocab_size: int, tokenizer=None,
               base: int = 0) -> Text:
    """The one validation of a client's text (an instruction or a notice).

    raw: a string or UTF-8 bytes (tokenised with ``tokenizer``: its checks name the field —
    not a string, not valid UTF-8, empty, too long), or a list / tuple of token ids (callers
    that tokenise themselves: training, tools, tests). base: text tokens already in the session
    that this text comes after (0 for an instruction, which replaces them). Raises
    :class:`FieldError` naming ``field``: more than ``max_tokens`` in the session, or an id
    outside the model's vocabulary ``[0, vocab_size)``.
    """
    if isinstance(raw, (list, tuple)):
        ids, text = [int(i) for i in raw], ""
    else:
        if tokenizer is None:
            raise TypeError(f"{field}: a string needs a tokenizer (or pass token ids)")
        try:
            ids = tokenizer.validate_text(raw, field, max_tokens)
        except ValueError as e:
            msg = str(e)
            raise FieldError(field, msg[len(field) + 2:] if msg.startswith(f"{field}: ")
                             else msg) from None
        text = bytes(raw).decode("utf-8") if isinstance(raw, (bytes, bytearray, memoryview)) \
            else raw
    total = base + len(ids)
    if total > max_tokens:
        where = f" ({base} already in this session)" if base else ""
        raise FieldError(field, f"{total} text tokens exceed the limit of {max_tokens}{where}")
    bad = [i for i in ids if not 0 <= i < vocab_size]
    if bad:
        raise FieldError(field, f"token id {bad[0]} outside the vocabulary [0, {vocab_size})")
    return Text(text, tuple(ids))


@dataclass
class TextUpdate:
    """A session's text after a pending instruction / notice, computed but not committed: the
    step attends to ``text`` instead of the session's cache; commit swaps it in."""
    text: TextKV                     # a new cache (instruction) or a copy with the notice added
    text_ids: list[list[int]]
    instruction: str
    notices: list[str]
    restart: bool                    # a new instruction: the LM's frame cache starts over


@dataclass
class DriveSession:
    n_layers: int
    memory_frames: int                       # Z
    frame_window: int                        # LM frames visible to a query, incl. its own
    lm_frame_stride: int
    text_capacity: int = 256                 # text tokens the text cache holds (max_text_tokens)
    tokens_per_frame: int = 128              # most visual tokens one frame can add (encoder's N)
    vehicle_id: str = ""                     # the client's label, echoed back
    seed: int = 0                            # LiDAR subsampling seed (with the frame index)
    controller: Controller = field(default_factory=Controller)
    memory: deque = field(default_factory=deque)        # previous ≤ Z encoder features (N, C)
    text: TextKV | None = None
    vis: VisualKV | None = None
    instruction: str = ""
    notices: list[str] = field(default_factory=list)
    text_ids: list[list[int]] = field(default_factory=list)   # token ids per text segment
    frames_seen: int = 0                      # sensor frames stepped in this session
    frames_since_reset: int = 0               # since the visual cache was last cleared
    last_frame_index: int = -1                # the client's index of the last frame stepped

    def __post_init__(self):
        if self.text is None:
            self.text = TextKV(self.n_layers, self.text_capacity)
        if self.vis is None:
            # the newest frame is computed outside the cache: it holds window − 1 frames
            self.vis = VisualKV(self.n_layers, self.frame_window - 1, self.tokens_per_frame)

    # ------------------------------------------------------------------ reading
    @property
    def commits_next(self) -> bool:
        """The next frame enters the LM cache (stride frames; always the first after a reset)."""
        return self.frames_since_reset % self.lm_frame_stride == 0

    @property
    def text_length(self) -> int:
        """Text tokens in the session (instruction and notices): a notice's budget base."""
        return self.text.length

    def nbytes(self) -> int:
        mem = sum(t.numel() * t.element_size() for t in self.memory)
        return mem + self.text.nbytes() + self.vis.nbytes()

    def empty_visual(self) -> VisualKV:
        """What a frame after a new instruction attends to: no cached frame, positions at 0."""
        return VisualKV(self.n_layers, self.frame_window - 1, self.tokens_per_frame)

    def clone(self) -> "DriveSession":
        """Deep copy (tensors cloned, controller copied) — for tests and callers wanting a
        snapshot; the model never needs one (a failed step changes nothing)."""
        s = DriveSession(self.n_layers, self.memory_frames, self.frame_window,
                         self.lm_frame_stride, self.text_capacity, self.tokens_per_frame,
                         self.vehicle_id, self.seed, self.controller.copy(),
                         text=self.text.clone(), vis=self.vis.clone())
        s.memory = deque(t.clone() for t in self.memory)
        s.instruction, s.notices = self.instruction, list(self.notices)
        s.text_ids = [list(x) for x in self.text_ids]
        s.frames_seen, s.frames_since_reset = self.frames_seen, self.frames_since_reset
        s.last_frame_index = self.last_frame_index
        return s

    # ------------------------------------------------------------------ commit (model only)
    # Called by VLDrive after everything of a step was computed; plain assignments and cache
    # bookkeeping, nothing here can fail halfway.
    def commit_text(self, update: TextUpdate | None) -> None:
        if update is None:
            return
        self.text, self.text_ids = update.text, update.text_ids
        self.instruction, self.notices = update.instruction, update.notices
        if update.restart:
            # a new instruction clears the LM's frame cache, as LMDrive clears its frame
            # buffer; the memory bank is kept
            self.vis.clear()
            self.frames_since_reset = 0

    def commit_frame(self, feat: torch.Tensor, new_rows: torch.Tensor, end_fired: bool,
                     clear_on_end: bool, controller: Controller | None = None,
                     frame_index: int | None = None) -> tuple[bool, int]:
        """Commit one stepped frame: feat (N, C) into the memory bank, its K/V new_rows
        (n_layers, 2, nkv, n, d) into the frame cache on stride frames. Returns (committed,
        frames evicted)."""
        self.memory.append(feat)
        while len(self.memory) > self.memory_frames:
            self.memory.popleft()
        committed = self.commits_next
        evicted = 0
        if committed:
            # the next frame sees at most window−1 cached frames plus itself
            evicted = self.vis.commit(new_rows)
        self.frames_seen += 1
        self.frames_since_reset += 1
        if controller is not None:
            self.controller = controller
        if frame_index is not None:
            self.last_frame_index = frame_index
        if end_fired and clear_on_end:
            self.end_instruction()
        return committed, evicted

    def end_instruction(self) -> None:
        """The instruction is done (P(end) fired): the frame cache and the notices go, the
        instruction stays, and the next frame starts a new LM sequence. The only place this
        clearing happens."""
        self.vis.clear()
        self.text.truncate(1)
        self.text_ids = self.text_ids[:1]
        self.notices = []
        self.frames_since_reset = 0

