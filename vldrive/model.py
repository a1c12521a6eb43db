"""VLDrive: encoder → CCDP → MEFA → lite LM with DDIA → heads.

Two entry points over the same weights:

* `forward_clip` — training / reference: a batch of clips of consecutive frames, the LM run
  over the whole token sequence with the explicit DDIA (and frame-window) mask.
* `step` — serving: one new frame for each of several sessions, batched with ragged kept counts,
  against each session's `DriveSession` (memory bank, text and visual KV caches, controller,
  texts), a pending instruction / notice applied inside the step. Equal to `forward_clip`
  over the same sequence (tests/test_incremental.py). A plain causal LM (the w/o-DDIA
  ablation) runs its window's sequence again each step instead (tests/test_ablations.py).

Frame stride: the memory bank takes every frame; the LM computes every frame against its cache
(so the newest frame is always predicted) but commits it to the cache only on stride frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import torch
import torch.nn as nn

from .config import VLDriveConfig
from .encoder import LMDriveEncoder
from .heads import Heads
from .lm import LiteLM, TokenLayout
from .mefa import MEFA, clip_memory_average, memory_average
from .control import ControlOutput, Controller
from .kv_cache import StepKV, TextKV
from .pruning import TokenReconstructor, TokenScorer, keep_mask, pack_kept
from .session import DriveSession, Text, TextUpdate, check_text


@dataclass
class FrameOutput:
    """One session's result of `VLDrive.step` (the SDK's `sim.client.StepResult` is the
    client's view of a step, a different thing)."""
    waypoints: torch.Tensor      # (K, 2) model frame (x right, forward = −y), metres
    end_logits: torch.Tensor     # (2,)
    end_prob: float
    end_fired: bool              # P(end) > threshold: the frame cache and notices were cleared
    kept_tokens: int
    committed: bool              # this frame entered the LM cache
    evicted_frames: int
    ok: bool = True              # False: a non-finite feature or output; nothing committed
    control: ControlOutput | None = None   # the controller's output, when a speed was given


@dataclass
class ClipOutput:
    waypoints: torch.Tensor      # (B, T, K, 2); meaningful where lm_frames
    end_logits: torch.Tensor     # (B, T, 2)
    lm_frames: torch.Tensor      # (B, T) bool
    keep: torch.Tensor           # (B, T, N) 0/1 mask (straight-through in training)
    log_probs: torch.Tensor      # (B, T, N, 2) scorer output
    feats: torch.Tensor          # (B, T, N, C) encoder features (reconstruction target)
    reconstruction: torch.Tensor | None   # (B, T, N, C) when the reconstruction branch ran
    connected: torch.Tensor | None = None  # (B, T) frames that went through the connector
                                           # (keep / reconstruction meaningful); None = all
    hidden: torch.Tensor | None = None     # (B, T, H) the LM's last hidden state per frame
                                           # (the heads' input; training's auxiliary heads)


class VLDrive(nn.Module):
    def __init__(self, cfg: VLDriveConfig, with_reconstruction: bool = False):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        e, lm = cfg.encoder, cfg.lm
        self.encoder = LMDriveEncoder(e)
        self.scorer = TokenScorer(e.d_model)
        self.mefa = MEFA(cfg.mefa, e.n_tokens, e.d_model, lm.hidden)
        self.lm = LiteLM(lm)
        self.heads = Heads(lm.hidden, cfg.heads)
        # training-only: never built for serving, never loaded from a serving checkpoint
        self.reconstructor = (TokenReconstructor(e.n_tokens, e.d_model, lm.hidden, cfg.pruning)
                              if with_reconstruction else None)

    @property
    def dtype(self) -> torch.dtype:
        return self.lm.embed_tokens.weight.dtype

    # ------------------------------------------------------------------ shared pieces
    def encode(self, inputs: dict) -> torch.Tensor:
        """Sensor dict (see encoder.py) → features (B, N, C). In eval mode, after
        `use_fast_encoder()`, through the inference fast path (vldrive.fast_encoder)."""
        fast = self.__dict__.get("_fast_encoder")
        if fast is not None and not self.training:
            return fast(inputs)
        return self.encoder(inputs)

    def use_fast_encoder(self, enable: bool = True) -> "VLDrive":
        """Build (or drop) the encoder's inference fast path: folded, cropped copies of the
        backbones, equal to the eager encoder up to float rounding. Build it after the final
        dtype / device move and weight load: it copies the weights it folds. It is kept out
        of the module tree (never in state_dict, never trained)."""
        from .fast_encoder import build_fast_encoder
        self.__dict__["_fast_encoder"] = (build_fast_encoder(self.encoder.eval())
                                          if enable else None)
        return self

    def connect(self, feats: torch.Tensor, mem_avg: torch.Tensor, sample: bool):
        """feats, mem_avg (B, N, C) → F^v (B, K, H), idx/valid (B, K), counts, mask, log_probs."""
        if self.cfg.pruning.enabled:
            log_probs = self.scorer(feats)                              # (B, N, 2)
            mask = keep_mask(log_probs, self.cfg.pruning.min_keep,
                             tau=self.cfg.pruning.gumbel_tau, sample=sample)   # (B, N)
        else:   # w/o CCDP: every token kept (log P(keep) = 0, log P(drop) = -inf)
            B, N = feats.shape[:2]
            mask = feats.new_ones(B, N, dtype=torch.float32)
            log_probs = torch.stack([torch.full_like(mask, -math.inf), torch.zeros_like(mask)],
                                    dim=-1)                             # (B, N, 2)
        idx, valid, counts = pack_kept(mask)
        fv = self.mefa(feats, mem_avg, idx, valid, mask)                # (B, K, H)
        return fv, idx, valid, counts, mask, log_probs

    # ------------------------------------------------------------------ session API
    def new_session(self, frame_window: int | None = None, lm_frame_stride: int | None = None,
                    *, vehicle_id: str = "", seed: int = 0,
                    controller: Controller | None = None) -> DriveSession:
        w = self.cfg.frame_window if frame_window is None else frame_window
        s = self.cfg.lm_frame_stride if lm_frame_stride is None else lm_frame_stride
        if w < 1:
            raise ValueError(f"frame_window: must be >= 1, got {w}")
        if s < 1:
            raise ValueError(f"lm_frame_stride: must be >= 1, got {s}")
        # the caches are sized for the worst case (every token of every frame kept)
        return DriveSession(self.cfg.lm.n_layers, self.cfg.mefa.memory_frames, w, s,
                            text_capacity=self.cfg.lm.max_text_tokens,
                            tokens_per_frame=self.cfg.encoder.n_tokens, vehicle_id=vehicle_id,
                            seed=seed, controller=controller or Controller())

    new_state = new_session          # the older name, kept for the tools that use it

    def check_text(self, raw, field: str, tokenizer=None, base: int = 0) -> Text:
        """`vldrive.session.check_text` with this model's limits (max_text_tokens, vocab) and,
        with ``lm.prepend_bos``, the tokenizer's BOS before a tokenised instruction."""
        bos = None
        if self.cfg.lm.prepend_bos and field == "instruction" and tokenizer is not None:
            bos = tokenizer.bos_id
            if bos is None:
                raise ValueError("lm.prepend_bos: the tokenizer has no BOS token")
        return check_text(raw, field, max_tokens=self.cfg.lm.max_text_tokens,
                          vocab_size=self.cfg.lm.vocab_size, tokenizer=tokenizer, base=base,
                          bos_id=bos)

    def _as_text(self, t, field: str, base: int) -> Text:
        # a Text was validated when it was made; token ids given directly are checked here
        return t if isinstance(t, Text) else self.check_text(t, field, base=base)

    def _stage_text(self, s: DriveSession, instruction, notice) -> TextUpdate | None:
        """The session's text after a pending instruction and / or notice (an instruction
        first: a frame's notice comes after its instruction), prefilled but not committed."""
        if instruction is None and notice is None:
            return None
        if instruction is not None:
            ins = self._as_text(instruction, "instruction", 0)
            text = TextKV(s.n_layers, s.text_capacity)        # the instruction replaces all
            k, v = self._prefill(list(ins.ids), [], [])
            text.write_segment(k, v, arrival=s.frames_seen, replace=True)
            upd = TextUpdate(text, [list(ins.ids)], ins.text, [], restart=True)
        else:
            upd = TextUpdate(s.text.clone(), [list(x) for x in s.text_ids], s.instruction,
                             list(s.notices), restart=False)
        if notice is not None:
            # a notice is a later text segment; frames from this one on attend to it
            no = self._as_text(notice, "notice", upd.text.length)
            k, v = self._prefill(list(no.ids), *upd.text.past())
            upd.text.write_segment(k, v, arrival=s.frames_seen)
            upd.text_ids.append(list(no.ids))
            upd.notices.append(no.text)
        return upd

    @torch.no_grad()
    def set_instruction(self, session: DriveSession, instruction: Text | list[int]) -> None:
        """New navigation instruction now (between frames): text restarts; the LM's frame
        cache is cleared (as LMDrive clears its frame buffer); the memory bank is kept. A
        frame's own instruction goes to `step` instead."""
        session.commit_text(self._stage_text(session, instruction, None))

    @torch.no_grad()
    def add_notice(self, session: DriveSession, notice: Text | list[int]) -> None:
        """A notice now (between frames): a later text segment the next frames attend to."""
        session.commit_text(self._stage_text(session, None, notice))

    def _prefill(self, ids: list[int], past_k, past_v):
        lm = self.cfg.lm
        if not ids:
            empty = self.lm.embed_tokens.weight.new_zeros(lm.n_kv_heads, 0, lm.head_dim)
            return [empty] * lm.n_layers, [empty] * lm.n_layers
        t = torch.tensor(ids, dtype=torch.long, device=self.lm.embed_tokens.weight.device)
        return self.lm.prefill_text(t, past_k, past_v)

    @torch.no_grad()
    def step(self, sessions: list[DriveSession], feats: torch.Tensor, clear_on_end: bool = True,
             *, instructions: list | None = None, notices: list | None = None,
             speeds: list[float | None] | None = None,
             frame_indices: list[int | None] | None = None) -> list[FrameOutput]:
        """One new frame per session. feats (B, N, C) encoder features, B = len(sessions).

        Per session b (each list aligned with ``sessions``, None entries / lists for none):
        instructions[b] / notices[b] a `Text` (or token ids) the frame carries, applied before
        the frame as `set_instruction` / `add_notice` would; speeds[b] the ego speed that the
        session's controller turns the waypoints into steer / throttle / brake with
        (FrameOutput.control); frame_indices[b] the client's frame index, recorded.

        Everything is computed before any session is touched, so an exception leaves every
        session unchanged: pending texts are prefilled into a `TextUpdate`, the LM writes the
        new frame's K/V into a per-step `StepKV`, the controller steps on a copy; the commit
        then swaps / copies them into the sessions. A session whose features or outputs are
        not finite is not committed at all (its text neither); its batch-mates are.
        """
        B = len(sessions)
        if feats.shape[0] != B:
            raise ValueError(f"feats: batch {feats.shape[0]} != {B} sessions")
        for name, xs in (("instructions", instructions), ("notices", notices),
                         ("speeds", speeds), ("frame_indices", frame_indices)):
            if xs is not None and len(xs) != B:
                raise ValueError(f"{name}: {len(xs)} entries != {B} sessions")
        none = [None] * B
        instructions, notices = instructions or none, notices or none
        speeds, frame_indices = speeds or none, frame_indices or none
        lm = self.cfg.lm
        feats = feats.to(self.dtype)
        updates = [self._stage_text(s, i, n) for s, i, n in zip(sessions, instructions, notices)]
        texts = [u.text if u is not None else s.text for s, u in zip(sessions, updates)]
        viss = [s.empty_visual() if u is not None and u.restart else s.vis
                for s, u in zip(sessions, updates)]
        mem_avg = torch.stack([
            memory_average(torch.stack(list(s.memory)) if s.memory else None, feats[b])
            for b, s in enumerate(sessions)])                           # (B, N, C)
        fv, _, _, counts, _, _ = self.connect(feats, mem_avg, sample=False)
        causal = lm.attention == "causal"
        kv = None
        if causal:
            h_last = self._causal_last_hidden(sessions, updates, fv, counts)   # (B, H)
        else:
            x = torch.cat([fv[b, :n] for b, n in enumerate(counts)], dim=0)  # (Σn, H)
            for v, n in zip(viss, counts):
                v.check_room(n)
            kv = StepKV(texts, viss, counts, lm.n_layers, lm.n_kv_heads, lm.head_dim, x.dtype,
                        x.device)
            h = self.lm.step_visual(x, counts, [v.next_pos for v in viss], kv)
            h_last = h[torch.tensor(counts).cumsum(0) - 1]                  # (B, H)
        wp, end = self.heads(h_last)                                    # (B, K, 2), (B, 2)
        p_end = torch.softmax(end.float(), dim=-1)[:, 1].tolist()
        wp, end = wp.float(), end.float()
        # a session whose features or outputs are not finite is not committed: its NaN/inf
        # would stay in its memory bank and caches for good. Its batch-mates are unaffected
        # (every layer is per row, attention per session) and commit as usual.
        ok = (torch.isfinite(feats).flatten(1).all(1) & torch.isfinite(wp).flatten(1).all(1)
              & torch.isfinite(end).all(1)).tolist()
        rows = [kv.new_rows(b) if ok[b] and kv is not None else None
                for b in range(B)]                                      # (L, 2, nkv, n_b, d)
        controls: list[tuple[Controller, ControlOutput] | None] = []
        wp_np = wp.cpu().numpy() if any(sp is not None for sp in speeds) else None
        for b, (s, sp) in enumerate(zip(sessions, speeds)):
            if sp is None or not ok[b]:
                controls.append(None)
                continue
            ctrl = s.controller.copy()                  # the PID windows commit with the rest
            controls.append((ctrl, ctrl.step(wp_np[b], sp)))

        # ---- commit: from here on nothing can fail halfway
        out = []
        for b, s in enumerate(sessions):
            if not ok[b]:
                out.append(FrameOutput(wp[b], end[b], p_end[b], False, counts[b], False, 0,
                                       ok=False))
                continue
            s.commit_text(updates[b])
            fired = p_end[b] > self.cfg.end_threshold
            ctrl, control = controls[b] or (None, None)
            tokens = fv[b, :counts[b]].clone() if causal else None    # (n_b, H)
            committed, evicted = s.commit_frame(feats[b], rows[b], fired, clear_on_end, ctrl,
                                                frame_indices[b], tokens)
            out.append(FrameOutput(wp[b], end[b], p_end[b], fired, counts[b], committed,
                                   evicted, control=control))
        return out

    def _causal_last_hidden(self, sessions: list[DriveSession], updates, fv: torch.Tensor,
                            counts: list[int]) -> torch.Tensor:
        """The new frame's last hidden state (B, H) under plain causal attention (w/o DDIA).

        Causal attention has no cache that stays exact as frames leave the window: every later
        token's hidden state depends on the evicted ones. So it is served as LMDrive serves its
        LLM: each step runs the whole sequence again — the texts, the window's cached LM frames
        (their visual tokens, kept in ``DriveSession.frames``) and the new frame — laid out as
        `forward_clip` lays out a clip whose LM frames are exactly those (a text segment
        right before the first LM frame that arrived at or after it). Sessions are batched
        as left-padded clips. fv (B, K, H) the new frames' visual tokens, counts[b] kept."""
        B, _, H = fv.shape
        per = []
        for b, (s, u) in enumerate(zip(sessions, updates)):
            frames = [] if u is not None and u.restart else list(s.frames)
            per.append(frames + [(s.frames_seen, fv[b, :counts[b]])])
        T = max(len(f) for f in per)
        K = max(int(e.shape[0]) for f in per for _, e in f)             # cached frames may hold more
        clip = fv.new_zeros(B * T, K, H)                                # (B·T, K, H)
        clip_counts = [0] * (B * T)
        lm_frames = torch.zeros(B, T, dtype=torch.bool)
        texts = []
        for b, (s, u, frames) in enumerate(zip(sessions, updates, per)):
            off = T - len(frames)                                       # left padding
            for i, (_, e) in enumerate(frames):
                clip[b * T + off + i, :e.shape[0]] = e
                clip_counts[b * T + off + i] = int(e.shape[0])
            lm_frames[b, off:] = True
            text = u.text if u is not None else s.text
            ids = u.text_ids if u is not None else s.text_ids
            segs = []
            for arrival, seg in zip(text.segment_arrivals, ids):
                t = next((off + i for i, (a, _) in enumerate(frames) if a >= arrival), T - 1)
                segs.append((t, list(seg)))
            texts.append(segs)
        x, layout, last_pos = self._build_sequences(clip, clip_counts, texts,
                                                    lm_frames.to(fv.device))
        h = self.lm.forward_full(x, layout, attention="causal")        # (B, L, H)
        return h[torch.arange(B, device=h.device), last_pos[:, -1]]     # (B, H)

    # ------------------------------------------------------------------ training / reference
    def forward_clip(self, feats: torch.Tensor, texts: list[list[tuple[int, list[int]]]],
                     lm_frames: torch.Tensor | None = None, sample: bool | None = None,
                     window: int | None = None,
                     frame_valid: torch.Tensor | None = None, lm_only: bool = False,
                     fused: bool = False) -> ClipOutput:
        """feats (B, T, N, C) encoder features of consecutive frames (the memory-bank rate).

        texts[b]: text segments (arrival frame, token ids) in arrival order; the instruction
        first (arrival 0). lm_frames (B, T) bool: frames that enter the LM sequence (default all).
        sample: Gumbel sampling for the keep mask (default: self.training).
        frame_valid (B, T) bool: clips of different lengths left-padded to T; padding enters
        neither the memory bank nor the LM (it should also be False in lm_frames).
        lm_only: run the connector (CCDP, MEFA, reconstruction) on the LM frames only — the
        others feed the memory bank alone, so their tokens are never used (training: half the
        connector cost at stride 2, none on padding); ``connected`` says which ran.
        fused: the LM's fused DDIA attention (``LiteLM.forward_full``).
        """
        B, T, N, C = feats.shape
        sample = self.training if sample is None else sample
        window = self.cfg.frame_window if window is None else window
        if lm_frames is None:
            lm_frames = torch.ones(B, T, dtype=torch.bool, device=feats.device)
        feats = feats.to(self.dtype)
        if frame_valid is not None:
            lm_frames = lm_frames & frame_valid
        mem_avg = clip_memory_average(feats, self.cfg.mefa.memory_frames, frame_valid)
        flat = feats.reshape(B * T, N, C)
        mem_flat = mem_avg.reshape(B * T, N, C)
        sel = lm_frames.reshape(-1) if lm_only else None              # (B·T,) connected frames
        if sel is not None:
            flat, mem_flat = flat[sel], mem_flat[sel]
        fv, idx, valid, counts, mask, log_probs = self.connect(flat, mem_flat, sample)
        rec = None
        if self.reconstructor is not None and self.training and self.cfg.pruning.enabled:
            rec = self.reconstructor(fv, idx, valid, mask, flat)        # (n, N, C)
        rows = None
        if sel is not None:        # scatter back to (B·T, …); unconnected frames stay zero
            n_all = B * T
            # F^v stays compact: the sequences gather frame (b, t) from its row among the
            # connected ones (rows), so no (B·T, K, H) copy enters the graph
            rank = (sel.long().cumsum(0) - 1).tolist()
            rows = [rank[i] if m else -1 for i, m in enumerate(sel.tolist())]
            mask = mask.new_zeros((n_all, N)).index_put((sel,), mask)
            log_probs = log_probs.new_zeros((n_all, N, 2)).index_put((sel,), log_probs)
            if rec is not None:
                rec = rec.new_zeros((n_all, N, C)).index_put((sel,), rec)
            it = iter(counts)
            counts = [next(it) if bool(m) else 0 for m in sel.tolist()]

        x, layout, last_pos = self._build_sequences(fv, counts, texts, lm_frames, rows)
        h = self.lm.forward_full(x, layout, window=window, fused=fused)  # (B, L, H)
        gather = last_pos.clamp(min=0)                                  # (B, T)
        h_last = h.gather(1, gather[..., None].expand(-1, -1, h.shape[-1]))  # (B, T, H)
        wp, end = self.heads(h_last)
        return ClipOutput(wp, end, lm_frames, mask.reshape(B, T, N),
                          log_probs.reshape(B, T, N, 2), feats,
                          None if rec is None else rec.reshape(B, T, N, C),
                          lm_frames if lm_only else None, h_last)

    def _build_sequences(self, fv: torch.Tensor, counts: list[int], texts, lm_frames,
                         rows: list[int] | None = None):
        """Lay out text segments and LM frames' visual tokens per clip, in insertion order
        (a notice goes right before the first frame at or after its arrival).

        fv (M, K, H) visual tokens; frame (b, t)'s are row ``rows[b·T + t]`` of fv (default
        b·T + t), its first counts[b·T + t] kept. The sequences are one gather from a table
        of every visual token, every text token's embedding and a zero row (the padding):
        slicing fv frame by frame instead gives each slice a backward that writes a gradient
        the size of the whole of fv (training: ~200 of them a step, a quarter of its time)."""
        B, T = lm_frames.shape
        M, K, H = fv.shape
        causal = self.cfg.lm.attention == "causal"
        dev = fv.device
        lm_host = lm_frames.tolist()
        ids_all: list[int] = []                     # every text token, in table order
        n_vis = M * K
        src_rows, attrs, lasts = [], [], []
        for b in range(B):
            src: list[int] = []                     # table row of each sequence position
            a = {k: [] for k in ("is_text", "pos", "segment", "arrival", "frame")}
            last = [-1] * T
            segs = list(texts[b])
            si, tpos, vpos, fidx = 0, 0, 0, 0

            def put_text(si, arrival, ids):
                nonlocal tpos
                n = len(ids)
                src.extend(range(n_vis + len(ids_all), n_vis + len(ids_all) + n))
                ids_all.extend(ids)
                a["is_text"] += [True] * n
                a["pos"] += list(range(tpos, tpos + n))
                a["segment"] += [si] * n
                a["arrival"] += [arrival] * n
                a["frame"] += [-1] * n
                tpos += n

            for t in range(T):
                if not lm_host[b][t]:
                    continue
                while si < len(segs) and segs[si][0] <= t:
                    put_text(si, *segs[si])
                    si += 1
                n = counts[b * T + t]
                r = b * T + t if rows is None else rows[b * T + t]
                src.extend(range(r * K, r * K + n))
                a["is_text"] += [False] * n
                a["pos"] += list(range(vpos, vpos + n))
                a["segment"] += [-1] * n
                a["arrival"] += [t] * n
                a["frame"] += [fidx] * n
                vpos += n
                fidx += 1
                last[t] = len(src) - 1
            while si < len(segs):
                put_text(si, *segs[si])
                si += 1
            if causal:
                a["pos"] = list(range(len(src)))   # a plain LLaMA: one position sequence
            src_rows.append(src)
            attrs.append(a)
            lasts.append(last)
        Lmax = max(len(s) for s in src_rows)
        pad_row = n_vis + len(ids_all)
        gather = torch.full((B, Lmax), pad_row, dtype=torch.long)
        cols = {k: torch.zeros(B, Lmax, dtype=torch.long) for k in ("pos", "segment", "arrival",
                                                                     "frame")}
        is_text = torch.zeros(B, Lmax, dtype=torch.bool)
        valid = torch.zeros(B, Lmax, dtype=torch.bool)
        for b, (s, a) in enumerate(zip(src_rows, attrs)):
            n = len(s)
            gather[b, :n] = torch.tensor(s, dtype=torch.long)
            is_text[b, :n] = torch.tensor(a["is_text"], dtype=torch.bool)
            valid[b, :n] = True
            for k in cols:
                cols[k][b, :n] = torch.tensor(a[k], dtype=torch.long)
        # the table: visual tokens, then text embeddings (fp32; cast to fv's dtype below, as
        # writing them into a tensor of fv's dtype did), then the zero padding row
        text = self.lm.embed_tokens(torch.tensor(ids_all, dtype=torch.long, device=dev))
        dt = torch.promote_types(fv.dtype, text.dtype)
        table = torch.cat([fv.reshape(n_vis, H).to(dt), text.to(dt),
                           text.new_zeros(1, H, dtype=dt)])              # (n_vis + n_txt + 1, H)
        x = table[gather.to(dev)].to(fv.dtype)                           # (B, Lmax, H)
        layout = TokenLayout(is_text.to(dev), cols["pos"].to(dev), cols["segment"].to(dev),
                             cols["arrival"].to(dev), cols["frame"].to(dev), valid.to(dev))
        return x, layout, torch.tensor(lasts, dtype=torch.long).to(dev)
