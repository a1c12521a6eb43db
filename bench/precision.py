#!/usr/bin/env python
"""fp32 against bf16 autocast on THIS machine, for the steps whose compute dtype is a choice:
the two training stages' steps, the feature cache's encoder pass and one serving step.

The project was first measured on a Xeon with AMX, where bf16 ran 4–6× faster than fp32 and
the training stages autocast to bf16. On a CPU without bf16 arithmetic torch emulates it; this
bench says by how much that costs each step, so that `vldrive.precision`'s defaults (bf16
autocast only where the CPU has native bf16) rest on a measurement. Each step runs on
synthetic inputs of the recipe's shapes (a fresh clone has no data), fp32 and bf16 interleaved,
``--reps`` timed repetitions each after one warm-up; the matmul peaks come from the same run.

* encoder step: `vldrive-mini`'s encoder, batch 32 frames (the mini-encoder recipe), forward +
  backward of a squared-output loss (the command head's cost is noise beside the backbones).
* LM step: batch 8 clips × 150 frames at LM stride 6 (candidate 42's recipe), the model with its
  reconstruction branch, `forward_clip(lm_only=True, fused=True)`, VLDrive loss, backward,
  clipping, AdamW (lr 0: every repetition times the same weights).
* feature cache: the fast encoder (the cache's path), batch 64, inference.
* serving step: the model's `step` for 8 sessions on one frame each (fast encoder), inference.

Usage: .venv/bin/python bench/precision.py [--reps 3] [--threads 2]
       → bench/results/precision.md / .json (run it alone)
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import torch  # noqa: E402

from vldrive.config import VLDriveConfig  # noqa: E402
from vldrive.fast_encoder import build_fast_encoder  # noqa: E402
from vldrive.losses import vldrive_loss  # noqa: E402
from vldrive.model import VLDrive  # noqa: E402
from vldrive.precision import describe, native_bf16  # noqa: E402
from vldrive.synthetic import synthetic_sensors  # noqa: E402

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def _amp(name: str) -> torch.autocast:
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=name == "bf16")


def peak_gflops(dtype: torch.dtype, n: int = 1024, reps: int = 3) -> float:
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t)
    return 2 * n ** 3 / min(ts) / 1e9


def encoder_step(cfg, batch: int):
    torch.manual_seed(0)
    enc = VLDrive(cfg).encoder.train()
    x = synthetic_sensors(cfg.encoder, batch, speed=3.0, points=20000,
                          generator=torch.Generator().manual_seed(1))

    def run(name):
        with _amp(name):
            y = enc(x)                                                   # (B, N, C)
        y.float().square().mean().backward()
        enc.zero_grad(set_to_none=True)
    return run


def lm_step(cfg, batch: int, frames: int, stride: int):
    from train_lm_step import make_batches
    torch.manual_seed(0)
    cfg.lm_frame_stride, cfg.frame_window = stride, 20
    model = VLDrive(cfg, with_reconstruction=True).train()
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=0.0)
    b = make_batches(cfg, 1, batch, frames, stride, seed=1)[0]

    def run(name):
        torch.manual_seed(7)
        feats = b["feats"] if name == "bf16" else b["feats"].float()
        with _amp(name):
            out = model.forward_clip(feats, b["texts"], lm_frames=b["lm"],
                                     frame_valid=b["valid"], lm_only=True, fused=True)
        terms = vldrive_loss(out, b["wp"], b["end"], model.cfg, frame_valid=b["valid"])
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
    return run


def cache_pass(cfg, batch: int):
    torch.manual_seed(0)
    fast = build_fast_encoder(VLDrive(cfg).encoder.eval())
    x = synthetic_sensors(cfg.encoder, batch, speed=3.0, points=20000,
                          generator=torch.Generator().manual_seed(2))

    def run(name):
        with torch.inference_mode(), _amp(name):
            fast(x)
    return run


def serving_step(cfg, sessions: int):
    """The server's dtype is the model's (`--dtype`), not autocast: a model per dtype. Each
    call: 8 fresh sessions told an instruction, the 8 frames encoded, one step for all."""
    from vldrive.tokenizer import default_tokenizer
    ins = default_tokenizer().encode("Turn left at the next intersection.")
    models = {}
    for name, dt in DTYPES.items():
        torch.manual_seed(0)
        m = VLDrive(cfg).to(dt).eval()
        m.use_fast_encoder()
        models[name] = m
    x = synthetic_sensors(cfg.encoder, sessions, speed=3.0, points=20000,
                          generator=torch.Generator().manual_seed(3))

    def run(name):
        m = models[name]
        states = [m.new_session() for _ in range(sessions)]
        for st in states:
            m.set_instruction(st, ins)
        with torch.inference_mode():
            m.step(states, m.encode(x))
    return run


def timed(fns: dict, reps: int) -> dict[str, list[float]]:
    for name, fn in fns.items():                 # warm-up (packing, allocator)
        fn(name)
    out = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():             # interleaved
            t = time.perf_counter()
            fn(name)
            out[name].append((time.perf_counter() - t) * 1e3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "precision"))
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = VLDriveConfig.from_name("vldrive-mini")
    peaks = {n: peak_gflops(dt) for n, dt in DTYPES.items()}
    cases = [
        ("encoder step (batch 32, fwd + bwd)", encoder_step(cfg, 32), 1200,
         "mini-encoder: 1200 steps"),
        ("LM step (8 clips × 150 frames, stride 6, fwd + bwd + AdamW)",
         lm_step(VLDriveConfig.from_name("vldrive-mini"), 8, 150, 6), 1800,
         "candidate 42: 1800 steps"),
        ("feature cache pass (fast encoder, batch 64)", cache_pass(cfg, 64), 45600 / 64,
         "45.6k frames"),
        ("serving step (8 sessions, fast encoder)", serving_step(cfg, 8), None, ""),
    ]
    rows = []
    for label, run, n, what in cases:
        fn = {name: run for name in DTYPES}
        t = timed(fn, a.reps)
        med = {k: statistics.median(v) for k, v in t.items()}
        rows.append(dict(step=label, fp32_ms=med["fp32"], bf16_ms=med["bf16"],
                         bf16_over_fp32=med["bf16"] / med["fp32"],
                         fp32_all=t["fp32"], bf16_all=t["bf16"],
                         stage_min=({k: v * n / 6e4 for k, v in med.items()} if n else None),
                         stage=what))
        print(f"{label}: fp32 {med['fp32']:.0f} ms, bf16 {med['bf16']:.0f} ms", flush=True)
    res = dict(date=datetime.date.today().isoformat(), machine=platform.machine(),
               cpu=describe(), native_bf16=native_bf16(), threads=a.threads,
               torch=torch.__version__, peak_gflops_1024=peaks, rows=rows, reps=a.reps)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out + ".json").write_text(json.dumps(res, indent=1))
    lines = [
        "# fp32 against bf16 on this machine (`bench/precision.py`)", "",
        f"- {res['date']}, {res['machine']}, {a.threads} threads, torch {res['torch']}; "
        f"{res['cpu']}",
        f"- matmul 1024³ peak: fp32 {peaks['fp32']:.1f} GFLOP/s, bf16 {peaks['bf16']:.1f} "
        f"GFLOP/s (bf16 / fp32 = {peaks['bf16'] / peaks['fp32']:.2f})",
        f"- synthetic inputs of the recipes' shapes; median of {a.reps} interleaved "
        "repetitions after a warm-up; training steps under bf16 autocast with fp32 weights, "
        "the serving step on a model cast to the dtype (the server's `--dtype`)", "",
        "| step | fp32 ms | bf16 ms | bf16 / fp32 | the stage at fp32 / bf16 (min) |",
        "|---|---:|---:|---:|---|"]
    for r in rows:
        st = (f"{r['stage']}: {r['stage_min']['fp32']:.1f} / {r['stage_min']['bf16']:.1f}"
              if r["stage_min"] else "–")
        lines.append(f"| {r['step']} | {r['fp32_ms']:.0f} | {r['bf16_ms']:.0f} | "
                     f"{r['bf16_over_fp32']:.2f} | {st} |")
    Path(a.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
