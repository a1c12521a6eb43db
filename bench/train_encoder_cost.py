#!/usr/bin/env python
"""What the encoder costs `make model`: the LM stage's feature cache and the encoder stage's step.

Two of `make model`'s steps are the encoder's: the encoder stage (1200 training steps × 32
frames, ~37 min) and the LM stage's feature cache (every frame encoded once, ~13 min of the
LM stage). Measured here, in one process, on frames of a real frame store (``--data``, a
collected dataset whose store `vldrive train` has built) or on synthetic sensors:

1. **feature cache**: ms per frame of `apps.data.features.build_feature_cache`'s inner loop
   (batch 64, bf16 autocast or fp32 as `vldrive train` picks on this CPU, `--dtype` to force,
   fp32 weights, the frames' `to_encoder_inputs` included), the
   eager encoder (every run before the fast path) against its inference fast path
   (`vldrive.fast_encoder`, the default now), interleaved repetitions;
2. **encoder step**: ms of one encoder-stage training step (forward + backward, batch 32,
   the same dtype), parameters and activations in the default layout against channels_last;
3. the machine's bf16 / fp32 matmul peak (2048³, same threads) and each path's achieved
   GFLOP/s on what it computes (torch's flop counter).

Usage: .venv/bin/python bench/train_encoder_cost.py [--data DIR] [--checkpoint DIR]
       [--threads 2] [--reps 5] [--dtype auto|bf16|fp32] [--out PREFIX]
       →  bench/results/train_encoder_cost.md / .json
Run it alone: a second busy process halves 2-thread torch.
"""
from __future__ import annotations

import argparse
import datetime
import glob
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from vldrive.checkpoint import load_checkpoint  # noqa: E402
from vldrive.config import default_checkpoint  # noqa: E402
from vldrive.fast_encoder import build_fast_encoder  # noqa: E402
from vldrive.sensors import SensorCodec  # noqa: E402


def wall_ms(fn) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e3


def batches(data: str | None, cfg, n: int, size: int, lut, seed: int):
    """``n`` input batches of ``size`` frames: random frames of the store under ``data``, or
    synthetic sensors (20,000 LiDAR points) where there is none."""
    from apps.data.frames import FrameStore, to_encoder_inputs
    rng = np.random.default_rng(seed)
    stores = sorted(glob.glob(os.path.join(data, ".vldrive", "frames-*", "store.json"))) \
        if data else []
    if stores:
        store = FrameStore(os.path.dirname(stores[0]))
        out = []
        for _ in range(n):
            items = [store.frames[j] for j in rng.integers(0, len(store.frames), size)]
            out.append(lambda items=items: to_encoder_inputs(store.batch(items), lut))
        return out, f"frames of {store.path} ({len(store.frames)} frames)"
    from vldrive.synthetic import synthetic_sensors
    return ([lambda i=i: synthetic_sensors(cfg.encoder, size, speed=3.0, points=20000,
                                           generator=torch.Generator().manual_seed(seed + i))
             for i in range(n)], "synthetic sensors, 20,000 LiDAR points")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=None, help="dataset whose frame store to read frames from")
    p.add_argument("--checkpoint", default=None, help="encoder weights (default: shipped model)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=9)
    p.add_argument("--dtype", choices=["auto", "bf16", "fp32"], default="auto",
                   help="compute dtype (autocast); auto: what `vldrive train` picks here, bf16 "
                        "where the CPU has bf16 arithmetic (vldrive.precision)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "train_encoder_cost"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from model_step import count_flops, machine_numbers
    from capacity import counted_flops

    ck = a.checkpoint or default_checkpoint()
    model, _ = load_checkpoint(ck)
    cfg = model.cfg
    lut = SensorCodec(cfg).lut
    from vldrive.precision import describe, native_bf16
    dt = a.dtype if a.dtype != "auto" else ("bf16" if native_bf16() else "fp32")
    amp = dict(device_type="cpu", dtype=torch.bfloat16, enabled=dt == "bf16")

    # 1. the feature cache's loop: inputs + encoder, eager against fast, interleaved
    enc = model.encoder.eval()
    fast = build_fast_encoder(enc)
    mk, source = batches(a.data, cfg, a.reps + 1, 64, lut, seed=0)
    xs = [f() for f in mk[:1]]                                       # warm-up batch
    with torch.inference_mode(), torch.autocast(**amp):
        enc(xs[0]), fast(xs[0])
        t = {"inputs": [], "eager": [], "fast": []}
        diff = 0.0
        for f in mk[1:]:
            t0 = time.perf_counter()
            x = f()
            t["inputs"].append((time.perf_counter() - t0) * 1e3 / 64)
            out = {}
            t["eager"].append(wall_ms(lambda: out.update(eager=enc(x))) / 64)
            t["fast"].append(wall_ms(lambda: out.update(fast=fast(x))) / 64)
            diff = max(diff, (out["fast"].float() - out["eager"].float()).abs().max().item())
        fl_eager = count_flops(lambda: enc(xs[0]))[0] / 64
        fl_fast = counted_flops(lambda: fast(xs[0])) / 64
    cache = {k: float(np.median(v)) for k, v in t.items()}
    cache_min = {k: float(np.min(v)) for k, v in t.items()}

    # 2. the encoder stage's step: forward + backward at batch 32, default layout vs channels_last
    model.encoder.train()
    mk32, _ = batches(a.data, cfg, a.reps + 1, 32, lut, seed=1)
    x32 = [f() for f in mk32]
    steps: dict[str, list[float]] = {"default": [], "channels_last": []}

    def one_step(x):
        with torch.autocast(**amp):
            y = model.encoder(x)                                      # (32, N, C)
        y.float().square().mean().backward()
        model.encoder.zero_grad(set_to_none=True)

    for layout in ("default", "channels_last", "default", "channels_last"):
        fmt = torch.channels_last if layout == "channels_last" else torch.contiguous_format
        model.encoder.to(memory_format=fmt)
        one_step(x32[0])
        steps[layout] += [wall_ms(lambda x=x: one_step(x)) for x in x32[1:]]
    model.encoder.to(memory_format=torch.contiguous_format)
    fl_step = count_flops(lambda: one_step(x32[0]))[0]
    step = {k: float(np.median(v)) for k, v in steps.items()}
    step_min = {k: float(np.min(v)) for k, v in steps.items()}

    # 3. the machine, same threads
    m = machine_numbers()
    peak_bf, peak_fp = m["matmul_2048_bf16_gflops"], m["matmul_2048_fp32_gflops"]
    peak = peak_bf if dt == "bf16" else peak_fp
    amp_name = "bf16 autocast" if dt == "bf16" else "fp32"

    def gfs(flop, ms):
        return flop / (ms * 1e-3) / 1e9

    rows = [
        (f"feature cache, eager encoder ({amp_name}, batch 64)", cache["eager"],
         cache_min["eager"], fl_eager),
        (f"feature cache, fast path ({amp_name}, batch 64)", cache["fast"], cache_min["fast"],
         fl_fast),
        (f"encoder step, default layout (fwd + bwd, batch 32, {amp_name}), per frame",
         step["default"] / 32,
         step_min["default"] / 32, fl_step / 32),
        ("encoder step, channels_last, per frame", step["channels_last"] / 32,
         step_min["channels_last"] / 32, fl_step / 32),
    ]
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join([".venv/bin/python bench/train_encoder_cost.py",
                                 *(argv if argv is not None else sys.argv[1:])]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
            "threads": a.threads, "checkpoint": ck, "frames": source, "dtype": dt,
            "cpu": describe(),
            "peaks_gflops": {"bf16": peak_bf, "fp32": peak_fp}}
    res = {"meta": meta, "feature_cache_ms_per_frame": cache, "encoder_step_ms": step,
           "feature_cache_ms_per_frame_min": cache_min, "encoder_step_ms_min": step_min,
           "fast_vs_eager_max_abs_diff": diff,
           "gflop_per_frame": {"eager": fl_eager / 1e9, "fast": fl_fast / 1e9,
                               "train_step": fl_step / 32 / 1e9},
           "raw": {"cache": t, "steps": steps}}
    Path(a.out + ".json").write_text(json.dumps(res, indent=1))
    L = ["# The encoder's share of `make model`: feature cache and encoder-stage step", "",
         f"- {meta['date']}, `{meta['command']}`, {meta['machine']}, {a.threads} torch threads; "
         f"{meta['cpu']}; compute {amp_name}",
         f"- encoder weights: `{ck}`; inputs: {source}",
         f"- machine peak (2048³ matmul, {a.threads} threads): bf16 {peak_bf:.0f} GFLOP/s, "
         f"fp32 {peak_fp:.0f} GFLOP/s",
         f"- median (min) over {a.reps} interleaved repetitions, wall clock (this VM's timings "
         "vary by ±30 % between runs: compare within a run); GFLOP counted by torch's "
         "flop counter on what each path computes (the fast path skips the LiDAR cells the "
         "crop throws away)", "",
         f"| what | ms / frame | GFLOP / frame | achieved GFLOP/s | share of {dt} peak |",
         "|---|---:|---:|---:|---:|"]
    for name, ms, ms_min, fl in rows:
        L.append(f"| {name} | {ms:.2f} ({ms_min:.2f}) | {fl / 1e9:.3f} | {gfs(fl, ms):.0f} | "
                 f"{100 * gfs(fl, ms) / peak:.1f}% |")
    L += ["",
          f"- feature cache: fast path **×{cache['eager'] / cache['fast']:.2f}** (of the minima "
          f"×{cache_min['eager'] / cache_min['fast']:.2f}) against the eager "
          f"encoder; reading and normalising the frames (`to_encoder_inputs`) "
          f"{cache['inputs']:.2f} ms / frame on top; largest |fast − eager| in bf16 "
          f"{diff:.3f} (rounding of two orders of summation; `tests/test_train.py` checks "
          "the fast path's bf16 error against the fp32 features is the eager path's)",
          f"- encoder step: channels_last **×{step['default'] / step['channels_last']:.2f}** "
          f"({step['default']:.0f} → {step['channels_last']:.0f} ms a step of 32 frames)"]
    Path(a.out + ".md").write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
