#!/usr/bin/env python
"""Training and serving steps with glibc's allocator as it is against `vldrive.malloc`
(freed memory kept in the process: no mmap / munmap, and so no page faults, per big tensor).

Each workload runs in its own process per mode, the modes interleaved (default, keep,
default, keep), so every process starts with a fresh heap as `vldrive train` does:

- **encoder step**: `make model`'s encoder stage (`mini-encoder`): the `vldrive-mini`
  encoder and the pre-training head, batch 32 synthetic frames (20,000 LiDAR points), bf16
  autocast, forward, backward, gradient clipping, AdamW;
- **LM step**: the LM stage of candidate 28's recipe (`bench/train_lm_step.py`'s batches:
  8 clips of 150 frames at stride 6), forward_clip + VLDrive loss + backward + AdamW;
- **serving step**: `model.encode` + `model.step` for 8 sessions (inference mode, bf16
  autocast), what one engine batch does.

Per step: the median wall time after the warm-up steps and the minor page faults
(`getrusage`), which say how much of the difference is the kernel mapping pages. The
machine's bf16 matmul peak is measured in the same run (this VM's speed varies: compare
within one run).

Usage: .venv/bin/python bench/malloc.py [--steps 8] [--warmup 3] [--threads 2]
       [--workloads encoder,lm,serve]  →  bench/results/malloc.md / .json  (run it alone)
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

WORKLOADS = {"encoder": "encoder step (batch 32, fwd + bwd + AdamW)",
             "lm": "LM step (8 clips × 150 frames, fwd + bwd + AdamW)",
             "serve": "serving step (8 sessions, encode + step)"}


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def child(workload: str, mode: str, steps: int, warmup: int, threads: int) -> dict:
    """One process: build the workload, run warmup + steps, time each."""
    from vldrive.malloc import keep_freed_memory, state
    if mode == "keep":
        keep_freed_memory()
    import torch
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    from vldrive.config import VLDriveConfig
    from vldrive.model import VLDrive
    from vldrive.synthetic import synthetic_sensors
    amp = dict(device_type="cpu", dtype=torch.bfloat16)
    cfg = VLDriveConfig.from_name("vldrive-mini")
    if workload == "encoder":
        from apps.pretrain_head import CommandWaypointHead
        model = VLDrive(cfg).train()
        head = CommandWaypointHead(cfg).train()
        params = list(model.encoder.parameters()) + list(head.parameters())
        opt = torch.optim.AdamW(params, lr=1e-4)
        xs = [synthetic_sensors(cfg.encoder, 32, speed=3.0, points=20000,
                                generator=torch.Generator().manual_seed(i)) for i in range(2)]
        ids = torch.zeros(32, dtype=torch.long)

        def one(i):
            with torch.autocast(**amp):
                feats = model.encoder(xs[i % 2])                        # (32, N, C)
                loss = head(feats, ids).float().abs().mean() + \
                    0.5 * head.lane_pose(feats).float().abs().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
    elif workload == "lm":
        from train_lm_step import make_batches, step
        cfg.lm_frame_stride, cfg.frame_window = 6, 20
        model = VLDrive(cfg, with_reconstruction=True).train()
        for p in model.encoder.parameters():
            p.requires_grad_(False)
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=1e-4)
        bs = make_batches(cfg, 2, 8, 150, 6, seed=1)

        def one(i):
            step(model, opt, params, bs[i % 2], seed=i)
            opt.step()
    elif workload == "serve":
        from vldrive.tokenizer import default_tokenizer
        model = VLDrive(cfg).eval()
        tok = default_tokenizer()
        states = [model.new_state() for _ in range(8)]
        for st in states:
            model.set_instruction(st, tok.encode("Turn left at the next intersection."))
        xs = [synthetic_sensors(cfg.encoder, 8, speed=3.0, points=20000,
                                generator=torch.Generator().manual_seed(i)) for i in range(2)]

        def one(i):
            with torch.inference_mode(), torch.autocast(**amp):
                model.step(states, model.encode(xs[i % 2]))
    else:
        raise ValueError(f"workload: unknown {workload!r}; choose from {', '.join(WORKLOADS)}")
    ms, faults = [], []
    for i in range(warmup + steps):
        f0, t0 = _faults(), time.perf_counter()
        one(i)
        if i >= warmup:
            ms.append((time.perf_counter() - t0) * 1e3)
            faults.append(_faults() - f0)
    return {"workload": workload, "mode": mode, "malloc": state(), "ms": ms, "faults": faults,
            "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2, help="processes per workload and mode")
    ap.add_argument("--workloads", default=",".join(WORKLOADS))
    ap.add_argument("--child", nargs=2, metavar=("WORKLOAD", "MODE"), help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "malloc"))
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child[0], a.child[1], a.steps, a.warmup, a.threads)))
        return 0
    wls = [w.strip() for w in a.workloads.split(",") if w.strip()]
    for w in wls:
        if w not in WORKLOADS:
            ap.error(f"--workloads: unknown {w!r}; choose from {', '.join(WORKLOADS)}")
    import torch
    torch.set_num_threads(a.threads)
    from model_step import machine_numbers
    peak = machine_numbers()["matmul_2048_bf16_gflops"]
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    env.pop("VLDRIVE_MALLOC", None)
    runs: dict[tuple[str, str], list[dict]] = {}
    for w in wls:
        for _ in range(a.rounds):
            for mode in ("default", "keep"):             # interleaved, a fresh process each
                out = subprocess.run(
                    [sys.executable, __file__, "--child", w, mode, "--steps", str(a.steps),
                     "--warmup", str(a.warmup), "--threads", str(a.threads)],
                    env=env, capture_output=True, text=True, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                runs.setdefault((w, mode), []).append(r)
                print(f"[malloc] {w} {mode}: median {statistics.median(r['ms']):.0f} ms, "
                      f"faults {statistics.median(r['faults']):.0f}", file=sys.stderr)
    peak_after = machine_numbers()["matmul_2048_bf16_gflops"]
    rows = []
    for w in wls:
        d = {m: runs[(w, m)] for m in ("default", "keep")}
        ms = {m: statistics.median([x for r in d[m] for x in r["ms"]]) for m in d}
        fl = {m: statistics.median([x for r in d[m] for x in r["faults"]]) for m in d}
        rss = {m: max(r["max_rss_mib"] for r in d[m]) for m in d}
        rows.append({"workload": w, "ms": ms, "faults": fl, "max_rss_mib": rss,
                     "speedup": ms["default"] / ms["keep"], "malloc": d["keep"][0]["malloc"]})
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join([".venv/bin/python bench/malloc.py",
                                 *(argv if argv is not None else sys.argv[1:])]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                       f"{platform.libc_ver()[0]} {platform.libc_ver()[1]}",
            "threads": a.threads, "steps": a.steps, "warmup": a.warmup, "rounds": a.rounds,
            "bf16_peak_gflops": [peak, peak_after]}
    Path(a.out + ".json").write_text(json.dumps({"meta": meta, "rows": rows,
                                                 "runs": {f"{w}/{m}": v for (w, m), v in
                                                          runs.items()}}, indent=1))
    L = ["# glibc's allocator as it is against `vldrive.malloc.keep_freed_memory`", "",
         f"- {meta['date']}, `{meta['command']}`, {meta['machine']}, {a.threads} torch threads",
         f"- machine bf16 matmul peak (2048³) before / after: {peak:.0f} / {peak_after:.0f} "
         "GFLOP/s (this VM's speed varies: compare within the run)",
         f"- per workload and mode {a.rounds} fresh processes, interleaved; median over their "
         f"{a.steps} steps each after {a.warmup} warm-up steps; minor page faults per step "
         "(getrusage)", "",
         "| workload | default ms / step | keep ms / step | × | default faults / step | "
         "keep faults / step | peak RSS default / keep (MiB) |",
         "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {WORKLOADS[r['workload']]} | {r['ms']['default']:.0f} | "
                 f"{r['ms']['keep']:.0f} | **{r['speedup']:.2f}** | "
                 f"{r['faults']['default']:.0f} | {r['faults']['keep']:.0f} | "
                 f"{r['max_rss_mib']['default']:.0f} / {r['max_rss_mib']['keep']:.0f} |")
    Path(a.out + ".md").write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
