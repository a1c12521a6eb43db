#!/usr/bin/env python
"""The LM part of one serving step, old vs new, at batch 1 / 8 / 32 (CPU, torch.inference_mode).

"new" = what `VLDrive.step` runs for the LM: `StepKV` (copy each session's text and visual
caches once into the padded batch tensor) + `LiteLM.step_visual` (one block loop, one batched
attention per layer). "old" = the previous implementation, copied below verbatim as
`old_step_visual` (per session × layer SDPA over ``torch.cat([text | cache | new])`` with keys
and values zero-padded to 2d); its caches are built in its own 2d layout from the same sessions
outside the timed region (the old state stored them that way), so both see identical inputs and
the script checks they agree.

Sessions: an instruction of TEXT tokens, a full window (frame_window − 1 cached frames) of
random K/V with ragged kept counts around keep_ratio × tokens per frame; each session gets a
different count for the new frame. Old and new are timed interleaved (noise from other users of
the machine hits both alike); medians are reported, and only the ratio within one run means
much on a shared machine.

Usage:  .venv/bin/python bench/lm_step.py [--quick]   → bench/results/lm_step.md
"""
from __future__ import annotations

import argparse
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vldrive.checkpoint import load_checkpoint                      # noqa: E402
from vldrive.config import VLDriveConfig                            # noqa: E402
from vldrive.kv_cache import StepKV                                 # noqa: E402
from vldrive.lm import LiteLM, apply_rope, rope_cos_sin             # noqa: E402
from vldrive.session import DriveSession                            # noqa: E402

TEXT = 16


# ----------------------------------------------------------------------------- the old code
def old_step_visual(self, x, lengths, start_pos, text_kv, vis_kv):
    """The previous `LiteLM.step_visual` (commit 6117ff1), unchanged but for `self` → lm."""
    d, theta = self.cfg.head_dim, self.cfg.rope_theta
    dtype = x.dtype
    scale = 1.0 / math.sqrt(d)
    rope = []
    for n, p in zip(lengths, start_pos):
        pos = torch.arange(p, p + n, device=x.device)
        rope.append(rope_cos_sin(pos, d, theta, dtype))           # (n, d) each
    new_k = [[] for _ in lengths]
    new_v = [[] for _ in lengths]
    causal = [torch.ones(n, n, dtype=torch.bool, device=x.device).tril() for n in lengths]
    for li, blk in enumerate(self.layers):
        q, k, v = blk.self_attn.qkv(blk.input_layernorm(x))     # (nh, S, d), (nkv, S, d)
        outs, off = [], 0
        for b, n in enumerate(lengths):
            qb, kb, vb = q[:, off:off + n], k[:, off:off + n], v[:, off:off + n]
            cos, sin = rope[b]
            rq, rk = apply_rope(qb, cos, sin), apply_rope(kb, cos, sin)
            k2_new = torch.cat([torch.zeros_like(rk), rk], dim=-1)        # (nkv, n, 2d)
            v2_new = torch.cat([vb, torch.zeros_like(vb)], dim=-1)        # (nkv, n, 2d)
            tk, tv = text_kv[b][0][li], text_kv[b][1][li]
            ck, cv = vis_kv[b][0][li], vis_kv[b][1][li]
            keys = torch.cat([tk, ck, k2_new], dim=1)                     # (nkv, S_b, 2d)
            vals = torch.cat([tv, cv, v2_new], dim=1)                     # (nkv, S_b, 2d)
            q2 = torch.cat([qb, rq], dim=-1)                              # (nh, n, 2d)
            prefix = tk.shape[1] + ck.shape[1]
            mask = torch.cat([torch.ones(n, prefix, dtype=torch.bool, device=x.device),
                              causal[b]], dim=1)                          # (n, S_b)
            o = F.scaled_dot_product_attention(q2[None], keys[None], vals[None],
                                               attn_mask=mask, scale=scale,
                                               enable_gqa=True)[0]       # (nh, n, 2d)
            outs.append(o[..., :d].transpose(0, 1).reshape(n, -1))
            new_k[b].append(k2_new)
            new_v[b].append(v2_new)
            off += n
        x = x + blk.self_attn.o_proj(torch.cat(outs, dim=0))
        x = x + blk.mlp(blk.post_attention_layernorm(x))
    return self.norm(x), new_k, new_v


def old_caches(st: DriveSession, n_layers: int):
    """The old per-session layout: text [k | 0], [v | 0]; visual [0 | R(k)], [v | 0]."""
    tk, tv = st.text.past()
    live = st.vis.buf.new_empty(st.vis.buf.shape[:3] + (st.vis.n_tokens, st.vis.buf.shape[-1]))
    st.vis.copy_live_to(live)
    z = torch.zeros_like
    text = ([torch.cat([tk[i], z(tk[i])], -1) for i in range(n_layers)],
            [torch.cat([tv[i], z(tv[i])], -1) for i in range(n_layers)])
    vis = ([torch.cat([z(live[i, 0]), live[i, 0]], -1) for i in range(n_layers)],
           [torch.cat([live[i, 1], z(live[i, 1])], -1) for i in range(n_layers)])
    return text, vis


# ----------------------------------------------------------------------------- set-up
def random_lm(cfg: VLDriveConfig, dtype) -> LiteLM:
    with torch.device("meta"):
        lm = LiteLM(cfg.lm)
    lm = lm.to_empty(device="cpu").to(dtype)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in lm.named_parameters():
            if "norm" in name:
                p.fill_(1.0)
            else:
                p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float32).to(dtype) * 0.02)
    return lm.eval()


def make_sessions(cfg: VLDriveConfig, lm: LiteLM, B: int, g: torch.Generator):
    c, e = cfg.lm, cfg.encoder
    dtype = lm.embed_tokens.weight.dtype
    keep = cfg.pruning.keep_ratio * e.n_tokens
    states = []
    for _ in range(B):
        st = DriveSession(c.n_layers, cfg.mefa.memory_frames, cfg.frame_window, 1,
                          c.max_text_tokens, e.n_tokens)
        ids = torch.randint(0, c.vocab_size, (TEXT,), generator=g)
        k, v = lm.prefill_text(ids, [], [])
        st.text.write_segment(k, v, 0, replace=True)
        for _ in range(cfg.frame_window - 1):
            n = int(torch.randint(int(keep * 0.7), int(keep * 1.3) + 1, (1,), generator=g))
            new = torch.randn(c.n_layers, 2, c.n_kv_heads, n, c.head_dim, generator=g)
            st.vis.commit(new.to(dtype))
        states.append(st)
    counts = [int(torch.randint(int(keep * 0.7), int(keep * 1.3) + 1, (1,), generator=g))
              for _ in range(B)]
    x = torch.randn(sum(counts), c.hidden, generator=g).to(dtype)
    return states, counts, x


def bench_case(cfg, lm, B, reps, g):
    c = cfg.lm
    states, counts, x = make_sessions(cfg, lm, B, g)
    start = [s.vis.next_pos for s in states]
    olds = [old_caches(s, c.n_layers) for s in states]
    text_kv, vis_kv = [o[0] for o in olds], [o[1] for o in olds]

    def new():
        kv = StepKV([s.text for s in states], [s.vis for s in states], counts, c.n_layers,
                    c.n_kv_heads, c.head_dim, x.dtype, x.device)
        return lm.step_visual(x, counts, start, kv)

    def old():
        return old_step_visual(lm, x, counts, start, text_kv, vis_kv)[0]

    with torch.inference_mode():
        a, b = new(), old()                                  # warm-up + agreement
        diff = (a.float() - b.float()).abs().max().item()
        t_new, t_old = [], []
        for _ in range(reps):
            for fn, acc in ((new, t_new), (old, t_old)):
                t0 = time.perf_counter()
                fn()
                acc.append(time.perf_counter() - t0)
    cached = statistics.mean(s.vis.n_tokens for s in states)
    return dict(old=statistics.median(t_old), new=statistics.median(t_new), diff=diff,
                kept=statistics.mean(counts), cached=cached)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "lm_step.md"))
    args = ap.parse_args(argv)
    torch.set_num_threads(min(2, torch.get_num_threads()))
    g = torch.Generator().manual_seed(0)
    cases = []
    mini_reps = {1: 30, 8: 15, 32: 8}
    for dtype in ("fp32", "bf16"):
        model, _ = load_checkpoint(ROOT / "checkpoints" / "vldrive-mini", dtype=dtype)
        for B in (1, 8, 32):
            reps = max(3, mini_reps[B] // (3 if args.quick else 1))
            cases.append(("vldrive-mini (checkpoint)", dtype, B,
                          bench_case(model.cfg, model.lm, B, reps, g)))
            print(cases[-1], flush=True)
        del model
    cfg = VLDriveConfig.from_name("vldrive-tinyllama")
    lm = random_lm(cfg, torch.bfloat16)
    for B in (1, 8):
        reps = 2 if args.quick else (5 if B == 1 else 3)
        cases.append(("vldrive-tinyllama (random)", "bf16", B, bench_case(cfg, lm, B, reps, g)))
        print(cases[-1], flush=True)

    L = ["# LM part of a serving step: old vs new", "",
         f"`bench/lm_step.py` on {platform.machine()}, torch {torch.__version__}, "
         f"{torch.get_num_threads()} threads, a machine shared with other users: compare the "
         "ratio within a row, not absolute times across runs. Full window (frame_window − 1 "
         f"cached frames), a {TEXT}-token instruction, ragged kept counts; median of "
         "interleaved repeats. old = per-session × per-layer SDPA over concatenated 2d-wide "
         "[text | cache | new] (the code before this change); new = `StepKV` gather + "
         "`LiteLM.step_visual` (batched attention, width-d K/V).", "",
         "| model | dtype | batch | kept/frame | cached tokens/session | old ms | new ms | "
         "speed-up | max |new − old| |",
         "|---|---|---|---|---|---|---|---|---|"]
    for name, dt, B, r in cases:
        L.append(f"| {name} | {dt} | {B} | {r['kept']:.1f} | {r['cached']:.0f} | "
                 f"{r['old'] * 1e3:.2f} | {r['new'] * 1e3:.2f} | {r['old'] / r['new']:.2f}× | "
                 f"{r['diff']:.1e} |")
    Path(args.out).write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
