#!/usr/bin/env python
"""Benchmark of one serving step of VLDrive on CPU, per preset × dtype.

What is measured (torch.inference_mode, random weights, synthetic sensors, batch 1):

1. Latency of one step at a FULL frame window (W = 40: 39 cached LM frames + the new one, plus
   a 12-token instruction), lm_frame_stride = 1 so every step commits and evicts one frame:
   encoder (`model.encode`) and `model.step` on precomputed encoder features, the latter split
   into connector (`model.connect`: CCDP scorer + MEFA), LM (`lm.step_visual`), heads, and
   "other" (memory average, cache commit/evict, Python glue).
2. FLOPs (torch.utils.flop_counter: matmul/conv/attention only, elementwise ops not counted)
   of one encode and of one full-window step, split the same way.
3. Achieved GFLOP/s of each part, next to this machine's matmul GFLOP/s (2048³ square, and a
   "skinny" 32×4096 @ 4096×11008 GEMM, the shape of an LM step) and memory read bandwidth.
4. LMDrive-style re-run: the LM over the whole 40-frame window + instruction
   (`lm.forward_full`, no KV cache) vs the incremental LM step (`lm.step_visual`); also the
   whole `forward_clip` (connector over all 40 frames + LM + heads) vs `model.step`.

Weights: built on the meta device, then the LM's linear/embedding weights are filled with
N(0, 0.02) values (tiled from a fixed random pool, for speed), RMSNorm weights 1, and every
other module gets its own default init (reset_parameters). The CCDP scorer's keep bias is
calibrated so ~R = keep_ratio of tokens are kept on the benchmark's encoder features.

Usage:  .venv/bin/python bench/model_step.py [--presets a,b] [--dtypes fp32,bf16] [--repeats N]
Writes bench/results/model_step.md and bench/results/model_step.json.
"""
from __future__ import annotations

import argparse
import datetime
import gc
import json
import os
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from vldrive.config import VLDriveConfig  # noqa: E402
from vldrive.lm import RMSNorm  # noqa: E402
from vldrive.model import VLDrive  # noqa: E402
from vldrive.synthetic import synthetic_sensors  # noqa: E402

ALL_PRESETS = ["vldrive-tiny", "vldrive-small", "vldrive-llama-star", "vldrive-tinyllama"]
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
BIG_PARAMS = 300e6          # presets above this count as "big" (fewer re-runs by default)
WINDOW = 40
TEXT_TOKENS = 12


# ------------------------------------------------------------------------------- small helpers
def pct(xs, p: float) -> float:
    """Linear-interpolated percentile, p in [0, 1] (nan for no samples)."""
    return float(np.percentile(list(xs), 100 * p)) if len(xs) else float("nan")


def med(xs):
    return pct(xs, 0.5)


def timed(fn, reps: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def free():
    gc.collect()


def fmt_ms(s: float) -> str:
    ms = s * 1e3
    return f"{ms:.0f}" if ms >= 100 else f"{ms:.1f}" if ms >= 1 else f"{ms:.2f}"


def fmt_g(x: float) -> str:
    return f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 1 else f"{x:.3f}"


class CpuMeter:
    """CPU time used by OTHER processes (in cores) over an interval, from /proc/stat minus this
    process's own ticks: a contention gauge (this machine is shared with test runs)."""

    def __init__(self):
        self.hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self.t0 = self.b0 = self.m0 = None

    @staticmethod
    def _busy() -> int | None:
        try:
            f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        except (OSError, ValueError):
            return None
        return sum(f) - f[3] - (f[4] if len(f) > 4 else 0)          # minus idle, iowait

    @staticmethod
    def _mine() -> int | None:
        try:
            f = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return int(f[11]) + int(f[12])                                   # utime + stime

    def start(self):
        self.t0, self.b0, self.m0 = time.perf_counter(), self._busy(), self._mine()
        return self

    def others_cores(self) -> float | None:
        b, m = self._busy(), self._mine()
        if None in (b, m, self.b0, self.m0):
            return None
        wall = time.perf_counter() - self.t0
        return max(0.0, ((b - self.b0) - (m - self.m0)) / self.hz / max(wall, 1e-9))


def wait_quiet(max_wait: float, threshold: float = 0.3, log=None) -> float:
    """Wait (up to max_wait s) until other processes use < threshold cores over 1 s."""
    t0 = time.perf_counter()
    while True:
        m = CpuMeter().start()
        time.sleep(1.0)
        busy = m.others_cores()
        if busy is None or busy < threshold or time.perf_counter() - t0 >= max_wait:
            waited = time.perf_counter() - t0
            if log is not None and waited > 1.5:
                log(f"  waited {waited:.0f} s for a quiet machine (others at {busy:.2f} cores)")
            return waited


# ------------------------------------------------------------------------------- machine numbers
def machine_numbers(reps: int = 7) -> dict:
    out = {}
    n = 2048
    for name, dt in DTYPES.items():
        a = torch.randn(n, n).to(dt)
        b = torch.randn(n, n).to(dt)
        ts = timed(lambda: torch.mm(a, b), reps, warmup=2)
        out[f"matmul_{n}_{name}_gflops"] = 2 * n ** 3 / med(ts) / 1e9
        # the shape of an LM step: ~32 tokens through a 4096→11008 projection (weights 180 MB
        # fp32, far beyond cache): how fast weights can be streamed through a GEMM
        m, k, nn_ = 32, 4096, 11008
        x = torch.randn(m, k).to(dt)
        w = torch.randn(nn_, k).to(dt)
        ts = timed(lambda: torch.nn.functional.linear(x, w), reps, warmup=2)
        out[f"skinny_{m}x{k}x{nn_}_{name}_gflops"] = 2 * m * k * nn_ / med(ts) / 1e9
        out[f"skinny_{m}x{k}x{nn_}_{name}_weight_gbs"] = w.numel() * w.element_size() / med(ts) / 1e9
        del a, b, x, w
    big = torch.ones(1 << 28)                       # 1 GiB fp32
    ts = timed(lambda: big.sum(), 5, warmup=1)
    out["mem_read_gbs"] = big.numel() * 4 / med(ts) / 1e9
    del big
    free()
    return out


# ------------------------------------------------------------------------------- model building
def build_model(name: str, seed: int = 0) -> tuple[VLDrive, float]:
    t0 = time.perf_counter()
    cfg = VLDriveConfig.from_name(name)
    with torch.device("meta"):
        model = VLDrive(cfg)
    model.to_empty(device="cpu")
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    pool = torch.randn((1 << 20) + 7, generator=g) * 0.02
    pool2 = torch.cat([pool, pool])
    P = pool.numel()

    def fill(t: torch.Tensor):
        flat = t.view(-1)
        off = int(torch.randint(0, P, (1,), generator=g))
        s = 0
        while s < flat.numel():
            e = min(flat.numel(), s + P)
            flat[s:e] = pool2[off:off + e - s]
            s = e

    lm_mods = set(model.lm.modules())
    with torch.no_grad():
        for p in model.parameters():
            p.requires_grad_(False)
            fill(p)                                   # default for anything without an init
        for mod in model.modules():
            if mod in lm_mods:
                if isinstance(mod, RMSNorm):
                    mod.weight.fill_(1.0)
                continue                              # LM linear/embedding: N(0, 0.02) as LLaMA
            if isinstance(mod, nn.MultiheadAttention):
                mod._reset_parameters()
            elif hasattr(mod, "reset_parameters"):
                mod.reset_parameters()                # encoder/scorer/MEFA/heads: module default
        for p in model.parameters():
            p.requires_grad_(False)
    model.eval()
    return model, time.perf_counter() - t0


@torch.no_grad()
def calibrate_scorer(model: VLDrive, feats: list[torch.Tensor]) -> float:
    """Shift the keep logit so ~keep_ratio of the tokens in `feats` have keep > drop."""
    R = model.cfg.pruning.keep_ratio
    lp = model.scorer(torch.cat(feats, dim=0))                     # (P, N, 2) fp32
    margin = (lp[..., 1] - lp[..., 0]).float().flatten()
    thr = float(torch.quantile(margin, 1.0 - R))
    model.scorer.score_mlp[-1].bias[1] -= thr
    lp = model.scorer(torch.cat(feats, dim=0))
    return float(((lp[..., 1] > lp[..., 0]).float().mean()))


# ------------------------------------------------------------------------------- probes
class Probe:
    """Times (and, while a FlopCounterMode is set, counts the FLOPs of) wrapped methods.

    The wrappers are instance attributes on this benchmark's model object only."""

    def __init__(self):
        self.counter: FlopCounterMode | None = None
        self.rec: dict[str, list[tuple[float, int | None]]] = defaultdict(list)

    def wrap(self, obj, attr: str, key: str):
        fn = getattr(obj, attr)

        def wrapper(*a, **k):
            f0 = self.counter.get_total_flops() if self.counter is not None else None
            t0 = time.perf_counter()
            out = fn(*a, **k)
            dt = time.perf_counter() - t0
            fl = self.counter.get_total_flops() - f0 if self.counter is not None else None
            self.rec[key].append((dt, fl))
            return out

        setattr(obj, attr, wrapper)

    def clear(self):
        self.rec = defaultdict(list)

    def times(self, key):
        return [t for t, _ in self.rec.get(key, [])]

    def flops(self, key):
        return sum(f for _, f in self.rec.get(key, []) if f is not None)


def count_flops(fn, probe: Probe | None = None):
    fc = FlopCounterMode(display=False)
    if probe is not None:
        probe.clear()
        probe.counter = fc
    try:
        with fc:
            out = fn()
    finally:
        if probe is not None:
            probe.counter = None
    return fc.get_total_flops(), out


def profile_step(fn, steps: int, top: int = 8) -> dict:
    """Top ops by self CPU time, and which SDPA kernels ran (inclusive share of the time)."""
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            fn()
    ev = list(prof.key_averages())
    rows = [e for e in ev if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in rows) or 1
    rows.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    sdpa = [{"kernel": e.key.replace("aten::_scaled_dot_product_", ""),
             "share": e.cpu_time_total / total, "calls_per_fn": e.count / steps}
            for e in ev if e.key.startswith("aten::_scaled_dot_product_")
            and not e.key.endswith("_attention")]
    sdpa.sort(key=lambda d: d["share"], reverse=True)
    return {"top": [{"op": e.key, "self_ms_per_fn": e.self_cpu_time_total / 1e3 / steps,
                     "share": e.self_cpu_time_total / total, "calls_per_fn": e.count / steps}
                    for e in rows[:top]],
            "sdpa": sdpa}


# ------------------------------------------------------------------------------- one configuration
def bench_dtype(model: VLDrive, preset: str, dname: str, repeats: int, rerun_repeats: int,
                log) -> dict:
    cfg = model.cfg
    dtype = DTYPES[dname]
    res: dict = {"preset": preset, "dtype": dname, "n_tokens": cfg.encoder.n_tokens}
    gen = torch.Generator().manual_seed(1234)
    P = max(repeats, 4)
    sensors = [synthetic_sensors(cfg.encoder, 1, generator=gen, speed=4.0) for _ in range(P)]
    ids = torch.randint(0, cfg.lm.vocab_size, (TEXT_TOKENS,), generator=gen).tolist()

    # ---- encoder: latency over P distinct frames (their features are the step inputs)
    model.encode(sensors[0])                                   # warm-up
    meter = CpuMeter().start()
    enc_t, pool = [], []
    for s in sensors:
        t0 = time.perf_counter()
        f = model.encode(s)
        enc_t.append(time.perf_counter() - t0)
        pool.append(f)
    res["encoder_s"] = enc_t
    res["others_cores_during_encoder"] = meter.others_cores()
    enc_flops, _ = count_flops(lambda: model.encode(sensors[0]))
    res["encoder_flops"] = enc_flops
    log(f"    encoder {fmt_ms(med(enc_t))} ms  {enc_flops / 1e9:.1f} GFLOP")

    res["calibrated_keep_fraction"] = calibrate_scorer(model, pool)

    probe = Probe()
    probe.wrap(model, "connect", "connector")
    probe.wrap(model.lm, "step_visual", "lm_step")
    probe.wrap(model.lm, "forward_full", "lm_full")
    probe.wrap(model.heads, "forward", "heads")

    # ---- fill the window: W-1 frames in the cache
    st = model.new_session(frame_window=WINDOW, lm_frame_stride=1)
    model.set_instruction(st, ids)
    seq: list[int] = []

    def do_step():
        j = len(seq) % P
        seq.append(j)
        return model.step([st], pool[j], clear_on_end=False)[0]

    t0 = time.perf_counter()
    for _ in range(WINDOW - 1):
        do_step()
    res["fill_s"] = time.perf_counter() - t0
    assert st.vis.n_frames == WINDOW - 1, st.vis.n_frames

    # ---- timed steps at a full window
    probe.clear()
    meter = CpuMeter().start()
    step_t, kept, cached = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = do_step()
        step_t.append(time.perf_counter() - t0)
        kept.append(r.kept_tokens)
        cached.append(st.vis.n_frames)
    assert all(c == WINDOW - 1 for c in cached), cached
    res["step_s"] = step_t
    res["others_cores_during_steps"] = meter.others_cores()
    res["kept_tokens"] = kept
    res["cached_tokens_after"] = st.vis.n_tokens
    parts = {k: probe.times(k) for k in ("connector", "lm_step", "heads")}
    res["step_parts_s"] = parts
    other = [t - sum(parts[k][i] for k in parts) for i, t in enumerate(step_t)]
    res["step_other_s"] = other
    log(f"    step    {fmt_ms(med(step_t))} ms (p90 {fmt_ms(pct(step_t, 0.9))})  "
        f"kept {sum(kept) / len(kept):.1f}  connector {fmt_ms(med(parts['connector']))}  "
        f"lm {fmt_ms(med(parts['lm_step']))}  heads {fmt_ms(med(parts['heads']))}  "
        f"other {fmt_ms(med(other))}")

    # ---- FLOPs of one full-window step (commits + evicts one more frame: window stays full)
    total, r = count_flops(do_step, probe)
    res["step_flops"] = total
    res["step_flops_parts"] = {k: probe.flops(k) for k in ("connector", "lm_step", "heads")}
    res["step_flops_kept"] = r.kept_tokens
    log(f"    step    {fmt_g(total / 1e9)} GFLOP  (kept {r.kept_tokens})")

    # ---- where the time goes (2 profiled steps)
    res["step_profile"] = profile_step(do_step, 2)
    assert st.vis.n_frames == WINDOW - 1

    # ---- LMDrive-style re-run over the last W frames (+ the instruction), no KV cache
    clip = torch.cat([pool[j] for j in seq[-WINDOW:]], dim=0)[None]     # (1, W, N, C)
    texts = [[(0, ids)]]

    def rerun():
        return model.forward_clip(clip, texts, sample=False, window=WINDOW)

    total, out = count_flops(rerun, probe)          # also the warm-up
    res["rerun_flops"] = total
    res["rerun_flops_parts"] = {k: probe.flops(k) for k in ("connector", "lm_full", "heads")}
    with torch.no_grad():
        keep = out.keep.reshape(WINDOW, -1).sum(-1)
    res["rerun_tokens"] = int(keep.sum()) + len(ids)
    probe.clear()
    meter = CpuMeter().start()
    clip_t = []
    for _ in range(rerun_repeats):
        t0 = time.perf_counter()
        rerun()
        clip_t.append(time.perf_counter() - t0)
    res["rerun_s"] = clip_t
    res["others_cores_during_reruns"] = meter.others_cores()
    res["rerun_parts_s"] = {k: probe.times(k) for k in ("connector", "lm_full", "heads")}
    log(f"    re-run  forward_clip {fmt_ms(med(clip_t))} ms, LM {fmt_ms(med(res['rerun_parts_s']['lm_full']))} ms "
        f"over {res['rerun_tokens']} tokens, {total / 1e9:.1f} GFLOP")
    del probe, pool, sensors, st, clip, out
    free()
    return res


def summarize(r: dict, n_params: int, lm_step_weight_bytes: int) -> dict:
    s = {"preset": r["preset"], "dtype": r["dtype"]}
    s["kept_mean"] = sum(r["kept_tokens"]) / len(r["kept_tokens"])
    s["n_tokens"] = r["n_tokens"]
    s["enc_ms"] = med(r["encoder_s"]) * 1e3
    s["enc_p90_ms"] = pct(r["encoder_s"], 0.9) * 1e3
    s["step_ms"] = med(r["step_s"]) * 1e3
    s["step_p90_ms"] = pct(r["step_s"], 0.9) * 1e3
    s["step_min_ms"] = min(r["step_s"]) * 1e3
    s["enc_min_ms"] = min(r["encoder_s"]) * 1e3
    s["others_cores"] = max(x for x in (r["others_cores_during_encoder"],
                                        r["others_cores_during_steps"],
                                        r["others_cores_during_reruns"], 0.0) if x is not None)
    for k, v in r["step_parts_s"].items():
        s[f"{k}_ms"] = med(v) * 1e3
    s["other_ms"] = med(r["step_other_s"]) * 1e3
    s["total_ms"] = s["enc_ms"] + s["step_ms"]
    s["enc_gflop"] = r["encoder_flops"] / 1e9
    s["step_gflop"] = r["step_flops"] / 1e9
    fp = r["step_flops_parts"]
    s["connector_gflop"] = fp["connector"] / 1e9
    s["lm_step_gflop"] = fp["lm_step"] / 1e9
    s["heads_gflop"] = fp["heads"] / 1e9
    s["enc_gflops"] = s["enc_gflop"] / (s["enc_ms"] / 1e3)
    s["step_gflops"] = s["step_gflop"] / (s["step_ms"] / 1e3)
    s["connector_gflops"] = s["connector_gflop"] / (s["connector_ms"] / 1e3)
    s["lm_step_gflops"] = s["lm_step_gflop"] / (s["lm_step_ms"] / 1e3)
    s["lm_step_weight_gb"] = lm_step_weight_bytes / 1e9
    s["lm_step_weight_gbs"] = s["lm_step_weight_gb"] / (s["lm_step_ms"] / 1e3)
    s["rerun_tokens"] = r["rerun_tokens"]
    s["rerun_lm_ms"] = med(r["rerun_parts_s"]["lm_full"]) * 1e3
    s["rerun_clip_ms"] = med(r["rerun_s"]) * 1e3
    rp = r["rerun_flops_parts"]
    s["rerun_lm_gflop"] = rp["lm_full"] / 1e9
    s["rerun_clip_gflop"] = r["rerun_flops"] / 1e9
    s["rerun_lm_gflops"] = s["rerun_lm_gflop"] / (s["rerun_lm_ms"] / 1e3)
    s["ratio_lm_time"] = s["rerun_lm_ms"] / s["lm_step_ms"]
    s["ratio_lm_flop"] = s["rerun_lm_gflop"] / s["lm_step_gflop"]
    # "LMDrive-style step": the new frame through the connector once (its F^v buffered, as
    # LMDrive buffers its Q-Former outputs), then the LM re-run over the window, then heads
    s["lmdrive_step_ms"] = s["connector_ms"] + s["rerun_lm_ms"] + s["heads_ms"]
    s["ratio_lmdrive_step_time"] = s["lmdrive_step_ms"] / s["step_ms"]
    s["ratio_clip_step_time"] = s["rerun_clip_ms"] / s["step_ms"]
    s["ratio_clip_step_flop"] = s["rerun_clip_gflop"] / s["step_gflop"]
    s["params_b"] = n_params / 1e9
    s["n_steps"] = len(r["step_s"])
    s["n_reruns"] = len(r["rerun_s"])
    return s


# ------------------------------------------------------------------------------- report
def markdown(meta: dict, rows: list[dict]) -> str:
    m = meta["machine"]
    L = []
    L.append("# VLDrive model step benchmark (CPU)\n")
    L.append(f"- date: {meta['date']}")
    L.append(f"- command: `{meta['command']}`")
    L.append(f"- machine: {meta['cpu']}, {meta['cores']} cores visible, torch {meta['torch']} "
             f"(CPU capability {meta['cpu_capability']}), torch threads {meta['threads']}, "
             f"load average at start/end {meta['loadavg_start']} / {meta['loadavg_end']}")
    e = meta["machine_end"]

    def both(key, f="{:.0f}"):
        return f"{f.format(m[key])} / {f.format(e[key])}"

    L.append("- machine numbers, measured at the start / at the end of the run:")
    L.append(f"  - matmul 2048³: fp32 {both('matmul_2048_fp32_gflops')} GFLOP/s, "
             f"bf16 {both('matmul_2048_bf16_gflops')} GFLOP/s "
             f"(bf16/fp32 {m['matmul_2048_bf16_gflops'] / m['matmul_2048_fp32_gflops']:.1f}× / "
             f"{e['matmul_2048_bf16_gflops'] / e['matmul_2048_fp32_gflops']:.1f}×)")
    L.append(f"  - skinny GEMM 32×4096 @ 4096×11008 (the LM-step shape, weights streamed from "
             f"memory): fp32 {both('skinny_32x4096x11008_fp32_gflops')} GFLOP/s "
             f"({both('skinny_32x4096x11008_fp32_weight_gbs', '{:.1f}')} GB/s of weights), bf16 "
             f"{both('skinny_32x4096x11008_bf16_gflops')} GFLOP/s "
             f"({both('skinny_32x4096x11008_bf16_weight_gbs', '{:.1f}')} GB/s)")
    L.append(f"  - memory read bandwidth (sum over 1 GiB fp32): {both('mem_read_gbs', '{:.1f}')} GB/s")
    L.append(f"- total runtime: {meta['runtime_s']:.0f} s")
    L.append("")
    L.append("Setup: batch 1, random weights (LM N(0, 0.02), rest module defaults), synthetic "
             "sensors; `frame_window=40`, `lm_frame_stride=1`, a 12-token instruction; each "
             "timed step sees 39 cached LM frames + its own (full window) and commits/evicts one "
             "frame. CCDP keep bias calibrated to keep ≈30% of the N encoder tokens. Median (p90) over "
             "the timed steps; FLOPs from `torch.utils.flop_counter` (matmul/conv/attention "
             "only).\n")
    L.append("## 1. Latency at a full 40-frame window (ms)\n")
    L.append("| preset | dtype | params | kept/frame | encoder | step (connector+LM+heads) | "
             "connector | LM | heads | other | **total** | steps | step min | other procs |")
    L.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for s in rows:
        L.append(f"| {s['preset']} | {s['dtype']} | {s['params_b']:.3f} B | {s['kept_mean']:.1f} / {s['n_tokens']} | "
                 f"{fmt_ms(s['enc_ms'] / 1e3)} ({fmt_ms(s['enc_p90_ms'] / 1e3)}) | "
                 f"{fmt_ms(s['step_ms'] / 1e3)} ({fmt_ms(s['step_p90_ms'] / 1e3)}) | "
                 f"{fmt_ms(s['connector_ms'] / 1e3)} | {fmt_ms(s['lm_step_ms'] / 1e3)} | "
                 f"{fmt_ms(s['heads_ms'] / 1e3)} | {fmt_ms(s['other_ms'] / 1e3)} | "
                 f"**{fmt_ms(s['total_ms'] / 1e3)}** | {s['n_steps']} | "
                 f"{fmt_ms(s['step_min_ms'] / 1e3)} | {s['others_cores']:.2f} |")
    L.append("\n`step` = `model.step` on precomputed encoder features; connector = CCDP scorer "
             "+ MEFA (`model.connect`); LM = `lm.step_visual` (new frame's tokens against the "
             "text + 39-frame KV cache); other = memory-bank average, cache commit/evict, glue. "
             "Part columns are medians of each part, so they need not sum to the step median. "
             "total = encoder median + step median. other procs = CPU cores used by other "
             "processes during the timed parts (max of encoder / steps / re-runs; the machine is "
             "shared, and with 2 cores any value above ~0.2 inflates the timings).\n")
    L.append("## 2. FLOPs and achieved throughput\n")
    L.append("| preset | dtype | encoder GFLOP | step GFLOP | (connector / LM / heads) | "
             "encoder GFLOP/s | step GFLOP/s | connector GFLOP/s | LM GFLOP/s | "
             "LM weights/step | LM weight GB/s |")
    L.append("|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for s in rows:
        L.append(f"| {s['preset']} | {s['dtype']} | {fmt_g(s['enc_gflop'])} | {fmt_g(s['step_gflop'])} | "
                 f"{fmt_g(s['connector_gflop'])} / {fmt_g(s['lm_step_gflop'])} / {fmt_g(s['heads_gflop'])} | "
                 f"{fmt_g(s['enc_gflops'])} | {fmt_g(s['step_gflops'])} | "
                 f"{fmt_g(s['connector_gflops'])} | {fmt_g(s['lm_step_gflops'])} | "
                 f"{fmt_g(s['lm_step_weight_gb'] * 1e3)} MB | {s['lm_step_weight_gbs']:.1f} |")
    L.append(f"\nCompare with the matmul peak above (fp32 {both('matmul_2048_fp32_gflops')}, "
             f"bf16 {both('matmul_2048_bf16_gflops')} GFLOP/s) and the skinny GEMM's weight "
             f"GB/s. LM weights/step = bytes of the LM "
             "layer + final-norm weights (embedding table excluded: a visual step never reads "
             "it); LM weight GB/s = that / LM step time.\n")
    L.append("## 3. LMDrive-style re-run (no KV cache) vs the incremental step\n")
    L.append("| preset | dtype | re-run tokens | LM step ms | LM re-run ms | **time ×** | "
             "LM step GFLOP | LM re-run GFLOP | **FLOP ×** | re-run GFLOP/s | "
             "LMDrive-style step ms (×) | forward_clip ms (× step) | forward_clip GFLOP (×) | re-runs |")
    L.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for s in rows:
        L.append(f"| {s['preset']} | {s['dtype']} | {s['rerun_tokens']} | {fmt_ms(s['lm_step_ms'] / 1e3)} | "
                 f"{fmt_ms(s['rerun_lm_ms'] / 1e3)} | **{s['ratio_lm_time']:.1f}×** | "
                 f"{fmt_g(s['lm_step_gflop'])} | {fmt_g(s['rerun_lm_gflop'])} | **{s['ratio_lm_flop']:.1f}×** | "
                 f"{fmt_g(s['rerun_lm_gflops'])} | "
                 f"{fmt_ms(s['lmdrive_step_ms'] / 1e3)} ({s['ratio_lmdrive_step_time']:.1f}×) | "
                 f"{fmt_ms(s['rerun_clip_ms'] / 1e3)} ({s['ratio_clip_step_time']:.1f}×) | "
                 f"{fmt_g(s['rerun_clip_gflop'])} ({s['ratio_clip_step_flop']:.1f}×) | {s['n_reruns']} |")
    L.append("\nLM step = `lm.step_visual`: one frame's kept tokens through every LM layer, "
             "attending to the cached K/V of the instruction and 39 frames. LM re-run = "
             "`lm.forward_full` over the instruction + all 40 frames' kept tokens with the "
             "explicit DDIA mask (this implementation computes two score matrices, with and "
             "without RoPE, so its attention FLOPs are ~1.5× a plain causal LLaMA's); neither "
             "side includes the connector or the heads. LMDrive-style step = connector on the "
             "new frame (from the step) + LM re-run + heads. forward_clip = connector over all 40 "
             "frames + LM re-run + heads at 40 frames, vs `model.step`.\n")
    L.append("## 4. Where a step's time goes (profiler, self CPU time, top ops)\n")
    L.append("Share of the profiled step's CPU time; SDPA = which attention kernel ran "
             "(inclusive share, calls per step: `attention_math` is the unfused fallback, "
             "`flash_attention_for_cpu` the fused kernel).\n")
    for s, r in zip(rows, meta["raw"]):
        pr = r["step_profile"]
        top = ", ".join(f"{e['op'].replace('aten::', '')} {e['share'] * 100:.0f}%"
                        for e in pr["top"][:6])
        sd = ", ".join(f"{d['kernel']} {d['share'] * 100:.0f}% ({d['calls_per_fn']:.0f})"
                       for d in pr["sdpa"])
        L.append(f"- {s['preset']} {s['dtype']}: {top}; SDPA: {sd or 'none'}")
    L.append("")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default=",".join(ALL_PRESETS))
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--repeats", type=int, default=10, help="timed steps (and encodes) per run")
    ap.add_argument("--big-repeats", type=int, default=None,
                    help="timed steps for the 1.1 B presets (default: --repeats)")
    ap.add_argument("--rerun-repeats", type=int, default=3,
                    help="timed LMDrive-style re-runs, small presets")
    ap.add_argument("--quiet-wait", type=float, default=30.0,
                    help="before each preset×dtype, wait up to this many s for other processes "
                         "to go quiet (0: never wait)")
    ap.add_argument("--big-rerun-repeats", type=int, default=2,
                    help="timed LMDrive-style re-runs, 1.1 B presets (after one counted run)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "model_step.md"))
    args = ap.parse_args(argv)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    for d in dtypes:
        if d not in DTYPES:
            ap.error(f"--dtypes: unknown dtype {d!r}; choose from {sorted(DTYPES)}")
    for p in presets:
        try:
            VLDriveConfig.from_name(p)              # fail early on a typo
        except ValueError as e:
            ap.error(f"--presets: {e}")

    t_start = time.perf_counter()
    load0 = _loadavg()
    torch.set_num_threads(args.threads)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    log(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    if args.quiet_wait > 0:
        wait_quiet(args.quiet_wait, log=log)
    machine = machine_numbers()
    log("machine: " + ", ".join(f"{k} {v:.1f}" for k, v in machine.items()))

    rows, raw = [], []
    with torch.inference_mode():
        for preset in presets:
            model, t_build = build_model(preset)
            n_params = sum(p.numel() for p in model.parameters())
            big = n_params > BIG_PARAMS
            log(f"{preset}: {n_params / 1e9:.3f} B params, built in {t_build:.1f} s")
            for dname in dtypes:
                if model.dtype != DTYPES[dname]:
                    model.to(DTYPES[dname])
                    free()
                lm_w = sum(p.numel() * p.element_size()
                           for n_, p in model.lm.named_parameters() if not n_.startswith("embed"))
                reps = (args.big_repeats or args.repeats) if big else args.repeats
                rr = args.big_rerun_repeats if big else args.rerun_repeats
                log(f"  {dname}: {reps} steps, {rr} re-runs")
                waited = wait_quiet(args.quiet_wait, log=log) if args.quiet_wait > 0 else 0.0
                t0 = time.perf_counter()
                r = bench_dtype(model, preset, dname, reps, rr, log)
                r["wall_s"] = time.perf_counter() - t0
                r["build_s"] = t_build
                r["waited_for_quiet_s"] = waited
                s = summarize(r, n_params, lm_w)
                r["summary"] = s
                rows.append(s)
                raw.append(r)
                log(f"  {dname} done in {r['wall_s']:.0f} s")
            del model
            free()

    if args.quiet_wait > 0:
        wait_quiet(args.quiet_wait, log=log)
    machine_end = machine_numbers()
    log("machine (end): " + ", ".join(f"{k} {v:.1f}" for k, v in machine_end.items()))
    runtime = time.perf_counter() - t_start
    meta = {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "machine": machine,
        "machine_end": machine_end,
        "runtime_s": runtime,
        "loadavg_start": load0,
        "loadavg_end": _loadavg(),
        "raw": raw,
    }
    md = markdown(meta, rows)
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md + "\n")
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1, default=str) + "\n")
    log(f"wrote {out} and {out.with_suffix('.json')} ({runtime:.0f} s)")
    return 0


def _loadavg() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


if __name__ == "__main__":
    sys.exit(main())
