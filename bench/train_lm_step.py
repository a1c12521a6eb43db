#!/usr/bin/env python
"""One LM-stage training step (what `make model`'s and every candidate's LM stage repeats 900
times), the per-frame slicing layout against the one-gather layout of `VLDrive._build_sequences`.

The step as `apps.train` runs it with candidate 28's recipe: batch 8 clips of 150 frames at LM
stride 6 (25 LM frames, a 20-LM-frame DDIA window), the `vldrive-mini` model with its
reconstruction branch, bf16 autocast, `forward_clip(lm_only=True, fused=True)`, the VLDrive
loss, backward, gradient clipping, AdamW. Clips are synthetic (random encoder features of
the cache's shape, an instruction and a notice per clip, left-padded lengths), so the bench
runs on a fresh clone; the model's keep mask and kept counts are its own.

"sliced" is the layout before: F^v scattered back to (B·T, K, H), then one slice per LM frame
and one embedding lookup per text segment, concatenated clip by clip — each slice's backward
writes a gradient the size of the whole of F^v. "gather" is today's: one table of every
visual token and text embedding, one index. Both are timed interleaved on identical batches;
the first step's loss and gradients are compared. The profile of the gather step (torch
profiler, self CPU time by op) says where the rest goes, and the machine's bf16 matmul peak
is measured in the same run.

Usage: .venv/bin/python bench/train_lm_step.py [--steps 6] [--threads 2]
       → bench/results/train_lm_step.md / .json   (run it alone: 2-thread torch halves when
       another process is busy)
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from vldrive.config import VLDriveConfig  # noqa: E402
from vldrive.losses import vldrive_loss  # noqa: E402
from vldrive.model import VLDrive  # noqa: E402


def sliced_build_sequences(self, fv, counts, texts, lm_frames, rows=None):
    """The layout as `_build_sequences` built it before the gather table (commit ead071a):
    compact F^v scattered back to one row per (b, t), a slice per frame, a lookup per text."""
    from vldrive.lm import TokenLayout
    B, T = lm_frames.shape
    if rows is not None:
        sel = torch.tensor([r >= 0 for r in rows])
        fv = fv.new_zeros((B * T,) + fv.shape[1:]).index_put((sel,), fv)
    emb, dev = self.lm.embed_tokens, fv.device
    seqs, attrs, lasts = [], [], []
    for b in range(B):
        pieces, a = [], {k: [] for k in ("is_text", "pos", "segment", "arrival", "frame")}
        last = torch.full((T,), -1, dtype=torch.long)
        segs, si, tpos, vpos, fidx, L = list(texts[b]), 0, 0, 0, 0, 0

        def put_text(si, arrival, ids):
            nonlocal tpos, L
            n = len(ids)
            pieces.append(emb(torch.tensor(ids, dtype=torch.long, device=dev)))
            a["is_text"] += [True] * n
            a["pos"] += list(range(tpos, tpos + n))
            a["segment"] += [si] * n
            a["arrival"] += [arrival] * n
            a["frame"] += [-1] * n
            tpos += n
            L += n

        for t in range(T):
            if not bool(lm_frames[b, t]):
                continue
            while si < len(segs) and segs[si][0] <= t:
                put_text(si, *segs[si])
                si += 1
            n = counts[b * T + t]
            pieces.append(fv[b * T + t, :n])
            a["is_text"] += [False] * n
            a["pos"] += list(range(vpos, vpos + n))
            a["segment"] += [-1] * n
            a["arrival"] += [t] * n
            a["frame"] += [fidx] * n
            vpos, fidx, L = vpos + n, fidx + 1, L + n
            last[t] = L - 1
        while si < len(segs):
            put_text(si, *segs[si])
            si += 1
        seqs.append(torch.cat(pieces, dim=0))
        attrs.append(a)
        lasts.append(last)
    Lmax, H = max(s.shape[0] for s in seqs), fv.shape[-1]
    x = fv.new_zeros(B, Lmax, H)
    cols = {k: torch.zeros(B, Lmax, dtype=torch.long) for k in ("pos", "segment", "arrival",
                                                                 "frame")}
    is_text = torch.zeros(B, Lmax, dtype=torch.bool)
    valid = torch.zeros(B, Lmax, dtype=torch.bool)
    for b, (s, a) in enumerate(zip(seqs, attrs)):
        n = s.shape[0]
        x[b, :n] = s
        is_text[b, :n] = torch.tensor(a["is_text"], dtype=torch.bool)
        valid[b, :n] = True
        for k in cols:
            cols[k][b, :n] = torch.tensor(a[k], dtype=torch.long)
    layout = TokenLayout(is_text, cols["pos"], cols["segment"], cols["arrival"], cols["frame"],
                         valid)
    return x, layout, torch.stack(lasts)


def make_batches(cfg, n, B, T, stride, seed):
    g = torch.Generator().manual_seed(seed)
    e, K = cfg.encoder, cfg.heads.num_waypoints
    out = []
    for _ in range(n):
        lens = [T] * (B - 2) + [T - 3 * stride, T // 2]             # two shorter clips
        valid = torch.stack([torch.arange(T) >= T - m for m in lens])
        lm = torch.stack([((T - 1 - torch.arange(T)) % stride) == 0 for _ in lens]) & valid
        texts = []
        for m in lens:
            ins = torch.randint(5, 200, (int(torch.randint(8, 16, (), generator=g)),),
                                generator=g).tolist()
            texts.append([(T - m + 10, ins), (T - m // 2, ins[:6])])   # instruction, notice
        out.append(dict(feats=torch.randn(B, T, e.n_tokens, e.d_model, generator=g)
                        .to(torch.bfloat16),
                        texts=texts, lm=lm, valid=valid,
                        wp=torch.randn(B, T, K, 2, generator=g) * 3,
                        end=(torch.rand(B, T, generator=g) < 0.02).long()))
    return out


def step(model, opt, params, b, seed):
    torch.manual_seed(seed)                      # the same Gumbel draws for both layouts
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.forward_clip(b["feats"], b["texts"], lm_frames=b["lm"],
                                 frame_valid=b["valid"], lm_only=True, fused=True)
    terms = vldrive_loss(out, b["wp"], b["end"], model.cfg, frame_valid=b["valid"])
    opt.zero_grad(set_to_none=True)
    terms.total.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    return terms


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=6, help="timed steps per layout")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--clip-frames", type=int, default=150)
    ap.add_argument("--stride", type=int, default=6)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "train_lm_step"))
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = VLDriveConfig.from_name("vldrive-mini")
    cfg.lm_frame_stride, cfg.frame_window = a.stride, 20
    model = VLDrive(cfg, with_reconstruction=True).train()
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    # lr 0: the weights stay put, so every repetition times the same model
    opt = torch.optim.AdamW(params, lr=0.0)
    batches = make_batches(cfg, a.steps + 1, a.batch, a.clip_frames, a.stride, seed=1)
    gather_fn = VLDrive._build_sequences
    layouts = {"sliced": sliced_build_sequences, "gather": gather_fn}

    # equality: the first batch's loss and gradients under each layout
    grads, losses = {}, {}
    for name, fn in layouts.items():
        VLDrive._build_sequences = fn
        t = step(model, opt, params, batches[0], seed=7)
        losses[name] = float(t.total)
        grads[name] = [p.grad.float().clone() if p.grad is not None else None for p in params]
    VLDrive._build_sequences = gather_fn
    diff = max(float((x - y).abs().max()) / max(float(y.abs().max()), 1e-12)
               for x, y in zip(grads["gather"], grads["sliced"]) if x is not None)
    loss_diff = abs(losses["gather"] - losses["sliced"])

    times = {n: [] for n in layouts}
    for i, b in enumerate(batches[1:]):
        for name, fn in layouts.items():             # interleaved
            VLDrive._build_sequences = fn
            t0 = time.perf_counter()
            step(model, opt, params, b, seed=100 + i)
            opt.step()
            times[name].append((time.perf_counter() - t0) * 1e3)
    VLDrive._build_sequences = gather_fn

    # where the gather step's time goes
    import torch.profiler as tp
    with tp.profile(activities=[tp.ProfilerActivity.CPU]) as prof:
        for i, b in enumerate(batches[1:3]):
            step(model, opt, params, b, seed=200 + i)
            opt.step()
    ev = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total_us = sum(e.self_cpu_time_total for e in ev)
    top = [(e.key, e.self_cpu_time_total / total_us) for e in ev[:10]]
    attn = sum(e.self_cpu_time_total for e in ev if "scaled_dot_product" in e.key) / total_us

    n = 2048
    x = torch.randn(n, n, dtype=torch.bfloat16)
    x @ x
    t0 = time.perf_counter()
    for _ in range(5):
        x @ x
    peak = 5 * 2 * n ** 3 / (time.perf_counter() - t0) / 1e9

    med = {k: statistics.median(v) for k, v in times.items()}
    res = {"date": datetime.date.today().isoformat(), "machine": platform.processor() or
           platform.machine(), "threads": a.threads, "batch": a.batch,
           "clip_frames": a.clip_frames, "stride": a.stride, "steps": a.steps,
           "ms_per_step": med, "ms_all": times, "speedup": med["sliced"] / med["gather"],
           "grad_max_rel_diff": diff, "loss_abs_diff": loss_diff, "bf16_peak_gflops": peak,
           "profile_top": top, "attention_share": attn}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    with open(a.out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    lines = [
        "# LM-stage training step: per-frame slicing vs one gather (`bench/train_lm_step.py`)",
        "",
        f"{res['date']}, {os.cpu_count()} cores, {a.threads} torch threads; batch {a.batch} "
        f"clips × {a.clip_frames} frames at LM stride {a.stride} (vldrive-mini, bf16 autocast, "
        f"fused DDIA, connector on LM frames only); medians of {a.steps} interleaved steps.",
        "",
        "| layout | ms / step | × vs sliced | 900 steps (min) |",
        "|---|---:|---:|---:|",
    ]
    for k in layouts:
        lines.append(f"| {k} | {med[k]:.0f} | {med['sliced'] / med[k]:.2f} | "
                     f"{med[k] * 900 / 6e4:.1f} |")
    lines += ["", f"First step: loss |Δ| {loss_diff:.2e}, gradients max |Δ| / max |g| "
              f"{diff:.2e} (the same Gumbel draws).", "",
              f"Machine bf16 matmul peak in the same run: {peak:.0f} GFLOP/s.", "",
              f"Where the gather step's time goes (self CPU, torch profiler, 2 steps): "
              f"attention (SDPA forward + backward) {100 * attn:.0f} %.", "",
              "| op | share |", "|---|---:|"]
    lines += [f"| `{k}` | {100 * s:.1f} % |" for k, s in top]
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
