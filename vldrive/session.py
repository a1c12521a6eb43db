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

Serialisation (for a journal that outlives the process, service/journal.py): a session is
written as a full snapshot (:meth:`DriveSession.to_record` / :meth:`DriveSession.from_record`)
plus the deltas of each commit since (:meth:`DriveSession.take_deltas` /
:meth:`DriveSession.apply_deltas`). A delta is exactly what the commit methods were given (the
memory-bank frame, the K/V rows the frame cache took, the new text segments, the controller's
windows, the frame index, whether the instruction ended), so replaying it runs the very same
commit code: the rebuilt session is bit-identical, stale ring rows included. Both are
safetensors bytes (tensors) with one JSON header in the metadata; never pickle.
"""
from __future__ import annotations

import json
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as _st_load, save as _st_save

from .control import Controller, ControllerConfig
from .errors import FieldError
from .kv_cache import TextKV, VisualKV, _empty

RECORD_VERSION = 1                # the layout of to_record / take_deltas; bumped on change

__all__ = ["Text", "EMPTY_TEXT", "check_text", "TextUpdate", "DriveSession"]


@dataclass(frozen=True)
class Text:
    """A validated text segment: the client's string ("" when token ids were given directly)
    and its token ids. Made by :func:`check_text`."""
    text: str
    ids: tuple[int, ...]


EMPTY_TEXT = Text("", ())         # a session opened without an instruction


def check_text(raw: Any, field: str, *, max_tokens: int, vocab_size: int, tokenizer=None,
               base: int = 0, bos_id: int | None = None) -> Text:
    """The one validation of a client's text (an instruction or a notice).

    raw: a string or UTF-8 bytes (tokenised with ``tokenizer``: its checks name the field —
    not a string, not valid UTF-8, empty, too long), or a list / tuple of token ids (callers
    that tokenise themselves: training, tools, tests). base: text tokens already in the session
    that this text comes after (0 for an instruction, which replaces them). Raises
    :class:`FieldError` naming ``field``: more than ``max_tokens`` in the session, or an id
    outside the model's vocabulary ``[0, vocab_size)``. bos_id: put before a tokenised
    text's ids (and counted in the budget) — the instruction of an LM with ``prepend_bos``.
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
        if bos_id is not None:       # the LM's sequence starts here (lm.prepend_bos)
            ids = [int(bos_id)] + ids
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
    # a plain causal LM (the w/o-DDIA ablation) has no exact cache as frames leave the window,
    # so it keeps the window's LM frames as their visual tokens instead and runs the sequence
    # again each step: (arrival = frames_seen when stepped, tokens (n, H)); DDIA leaves it empty
    frames: deque = field(default_factory=deque)
    instruction: str = ""
    notices: list[str] = field(default_factory=list)
    text_ids: list[list[int]] = field(default_factory=list)   # token ids per text segment
    frames_seen: int = 0                      # sensor frames stepped in this session
    frames_since_reset: int = 0               # since the visual cache was last cleared
    last_frame_index: int = -1                # the client's index of the last frame stepped
    # commits since the last take_deltas(), when a journal wants them (None: not recorded).
    # Entries hold references to tensors no later step writes to (new rows, a frame's
    # features, a new text buffer); take_deltas serialises and clears them.
    pending: list | None = field(default=None, repr=False, compare=False)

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
    def cached_frames(self) -> int:
        """LM frames the next frame attends to besides itself."""
        return len(self.frames) or self.vis.n_frames

    @property
    def cached_tokens(self) -> int:
        return self.text.length + (sum(int(e.shape[0]) for _, e in self.frames)
                                   or self.vis.n_tokens)

    @property
    def text_length(self) -> int:
        """Text tokens in the session (instruction and notices): a notice's budget base."""
        return self.text.length

    def nbytes(self) -> int:
        mem = sum(t.numel() * t.element_size() for t in self.memory)
        mem += sum(e.numel() * e.element_size() for _, e in self.frames)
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
        s.frames = deque((a, e.clone()) for a, e in self.frames)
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
        if self.pending is not None:
            # the new segments: all of a new instruction's text, else what follows the
            # current text (a notice is written after it into a copy of the same buffer)
            base = 0 if update.restart else self.text.length
            t = update.text
            rows = (t.buf[:, :, :, base:t.length] if t.buf is not None and t.length > base
                    else None)
            self.pending.append(({"kind": "text", "restart": update.restart, "base": base,
                                  "lengths": list(t.segment_lengths),
                                  "arrivals": list(t.segment_arrivals),
                                  "text_ids": [list(x) for x in update.text_ids],
                                  "instruction": update.instruction,
                                  "notices": list(update.notices)}, {"rows": rows}))
        self.text, self.text_ids = update.text, update.text_ids
        self.instruction, self.notices = update.instruction, update.notices
        if update.restart:
            # a new instruction clears the LM's frame cache, as LMDrive clears its frame
            # buffer; the memory bank is kept
            self.vis.clear()
            self.frames.clear()
            self.frames_since_reset = 0

    def commit_frame(self, feat: torch.Tensor, new_rows: torch.Tensor, end_fired: bool,
                     clear_on_end: bool, controller: Controller | None = None,
                     frame_index: int | None = None,
                     frame_tokens: torch.Tensor | None = None) -> tuple[bool, int]:
        """Commit one stepped frame: feat (N, C) into the memory bank, its K/V new_rows
        (n_layers, 2, nkv, n, d) into the frame cache on stride frames — or, for a causal LM,
        its visual tokens frame_tokens (n, H) into ``frames``. Returns (committed, frames
        evicted)."""
        self.memory.append(feat)
        while len(self.memory) > self.memory_frames:
            self.memory.popleft()
        committed = self.commits_next
        if self.pending is not None:
            self.pending.append(({"kind": "frame", "clear": bool(end_fired and clear_on_end),
                                  "controller": None if controller is None
                                  else controller.state_dict(),
                                  "frame_index": frame_index},
                                 {"feat": feat, "rows": new_rows if committed else None,
                                  "tokens": frame_tokens if committed else None}))
        evicted = 0
        if committed and frame_tokens is not None:
            # the same window as the cache below: at most window−1 frames besides the next
            self.frames.append((self.frames_seen, frame_tokens))
            while len(self.frames) > self.frame_window - 1:
                self.frames.popleft()
                evicted += 1
        elif committed:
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
        self.frames.clear()
        self.text.truncate(1)
        self.text_ids = self.text_ids[:1]
        self.notices = []
        self.frames_since_reset = 0


    # ------------------------------------------------------------------ serialisation
    def to_record(self) -> bytes:
        """The whole session as bytes (safetensors; one JSON header in its metadata): every
        buffer at full capacity, so :meth:`from_record` gives a bit-identical session."""
        tensors: dict[str, torch.Tensor] = {}
        if self.memory:
            tensors["memory"] = torch.stack(list(self.memory))          # (M, N, C)
        if self.text.buf is not None:
            tensors["text"] = self.text.buf                             # (L, 2, nkv, cap, d)
        if self.vis.buf is not None:
            tensors["vis"] = self.vis.buf                               # (L, 2, nkv, cap, d)
        if self.frames:
            tensors["frames"] = torch.cat([e for _, e in self.frames])  # (Σn, H)
        head = {
            "record": RECORD_VERSION,
            "n_layers": self.n_layers, "memory_frames": self.memory_frames,
            "frame_window": self.frame_window, "lm_frame_stride": self.lm_frame_stride,
            "text_capacity": self.text_capacity, "tokens_per_frame": self.tokens_per_frame,
            "vehicle_id": self.vehicle_id, "seed": self.seed,
            "controller_config": asdict(self.controller.config),
            "controller": self.controller.state_dict(),
            "text_lengths": list(self.text.segment_lengths),
            "text_arrivals": list(self.text.segment_arrivals),
            "vis_start": self.vis.start, "vis_tokens": self.vis.n_tokens,
            "vis_next_pos": self.vis.next_pos, "vis_frames": list(self.vis.frame_lengths),
            "frame_arrivals": [a for a, _ in self.frames],
            "frame_tokens": [int(e.shape[0]) for _, e in self.frames],
            "instruction": self.instruction, "notices": list(self.notices),
            "text_ids": [list(x) for x in self.text_ids],
            "frames_seen": self.frames_seen, "frames_since_reset": self.frames_since_reset,
            "last_frame_index": self.last_frame_index,
        }
        return _pack(head, tensors)

    @classmethod
    def from_record(cls, data: bytes, device: torch.device | str | None = None) -> "DriveSession":
        """The session :meth:`to_record` wrote (ValueError naming ``record`` if it is not one)."""
        h, t = _unpack(data, "record", device)
        cfg = ControllerConfig(**h["controller_config"])
        ctrl = Controller(cfg)
        ctrl.load_state_dict(h["controller"])
        s = cls(h["n_layers"], h["memory_frames"], h["frame_window"], h["lm_frame_stride"],
                h["text_capacity"], h["tokens_per_frame"], h["vehicle_id"], h["seed"], ctrl)
        if "memory" in t:
            s.memory = deque(t["memory"].unbind(0))
        s.text.buf = t.get("text")
        s.text.segment_lengths = list(h["text_lengths"])
        s.text.segment_arrivals = list(h["text_arrivals"])
        s.vis.buf = t.get("vis")
        s.vis.start, s.vis._n_tokens = h["vis_start"], h["vis_tokens"]
        s.vis.next_pos, s.vis.frame_lengths = h["vis_next_pos"], deque(h["vis_frames"])
        if h.get("frame_tokens"):         # absent in records of builds before causal serving
            toks = t["frames"].split(h["frame_tokens"])
            s.frames = deque(zip(h["frame_arrivals"], toks))
        s.instruction, s.notices = h["instruction"], list(h["notices"])
        s.text_ids = [list(x) for x in h["text_ids"]]
        s.frames_seen, s.frames_since_reset = h["frames_seen"], h["frames_since_reset"]
        s.last_frame_index = h["last_frame_index"]
        return s

    def take_deltas(self) -> bytes | None:
        """The commits since the last call, as bytes for :meth:`apply_deltas` (None if there
        were none); starts recording if it was off."""
        entries, self.pending = self.pending or [], []
        if not entries:
            return None
        head, tensors = [], {}
        for i, (meta, ts) in enumerate(entries):
            names = {}
            for k, v in ts.items():
                if v is not None:
                    names[k] = f"{i}.{k}"
                    tensors[names[k]] = v
            head.append({**meta, "tensors": names})
        return _pack({"record": RECORD_VERSION, "deltas": head}, tensors)

    def apply_deltas(self, data: bytes) -> None:
        """Replay what :meth:`take_deltas` wrote, through the same commit methods."""
        h, t = _unpack(data, "deltas", self._device())
        pending, self.pending = self.pending, None          # a replay records nothing
        try:
            for d in h["deltas"]:
                ts = {k: t[name] for k, name in d["tensors"].items()}
                if d["kind"] == "text":
                    text = TextKV(self.n_layers, self.text_capacity) if d["restart"] else self.text
                    rows = ts.get("rows")                   # (L, 2, nkv, n, d)
                    if rows is not None:
                        if text.buf is None:
                            text.buf = _empty((*rows.shape[:3], text.capacity, rows.shape[4]),
                                              rows.dtype, rows.device)
                        text.buf[:, :, :, d["base"]:d["base"] + rows.shape[3]] = rows
                    text.segment_lengths = list(d["lengths"])
                    text.segment_arrivals = list(d["arrivals"])
                    self.commit_text(TextUpdate(text, [list(x) for x in d["text_ids"]],
                                                d["instruction"], list(d["notices"]),
                                                d["restart"]))
                elif d["kind"] == "frame":
                    ctrl = None
                    if d["controller"] is not None:
                        ctrl = self.controller.copy()
                        ctrl.load_state_dict(d["controller"])
                    self.commit_frame(ts["feat"], ts.get("rows"), d["clear"], True, ctrl,
                                      d["frame_index"], ts.get("tokens"))
                else:
                    raise ValueError(f"deltas: unknown kind {d['kind']!r}")
        finally:
            self.pending = pending

    def _device(self):
        for t in (self.text.buf, self.vis.buf, *self.memory, *(e for _, e in self.frames)):
            if t is not None:
                return t.device
        return None


def _pack(head: dict, tensors: dict[str, torch.Tensor]) -> bytes:
    ts = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    return _st_save(ts, metadata={"vldrive": json.dumps(head, separators=(",", ":"))})


def _unpack(data: bytes, what: str, device) -> tuple[dict, dict[str, torch.Tensor]]:
    try:
        meta = json.loads(_st_metadata(data)["vldrive"])
        with torch.inference_mode(False):
            # plain tensors (not inference ones): the caches are written in place later
            tensors = _st_load(bytes(data))
            if device is not None:
                tensors = {k: v.to(device) for k, v in tensors.items()}
    except (KeyError, ValueError, SafetensorError) as e:
        raise ValueError(f"{what}: not a session {what}: {e}") from None
    if (what == "deltas") != ("deltas" in meta):
        other = "snapshot" if what == "deltas" else "delta list"
        raise ValueError(f"{what}: not a session {what} (a {other})")
    if meta.get("record") != RECORD_VERSION:
        raise ValueError(f"{what}: record version {meta.get('record')!r}, "
                         f"this build reads {RECORD_VERSION}")
    return meta, tensors


def _st_metadata(data: bytes) -> dict:
    """The safetensors header's __metadata__ (8-byte little-endian length, then JSON)."""
    n = int.from_bytes(bytes(data[:8]), "little")
    if not 0 < n <= len(data) - 8:
        raise ValueError("truncated header")
    return json.loads(bytes(data[8:8 + n])).get("__metadata__") or {}
