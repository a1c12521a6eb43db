#!/usr/bin/env python
"""The encoder's inference fast path (vldrive.fast_encoder) against the eager encoder.

The shipped checkpoint, synthetic sensors (20,000 LiDAR points), one torch thread (the server's
default worker layout), fp32 and bf16, batch 1 / 4 / 16. Eager and fast run interleaved, each
repetition timed in CPU time of this process; the table gives the minimum and the median per
frame (this VM's timings vary by ±30% between runs: compare within a row). Also: the largest
difference between the two (fp32 must stay ≲ 1e-5 relative) and the stages of the fast path.

Usage: .venv/bin/python bench/encoder.py [--reps 9] → bench/results/encoder.md / .json
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from vldrive.checkpoint import load_checkpoint  # noqa: E402
from vldrive.config import default_checkpoint  # noqa: E402
from vldrive.fast_encoder import build_fast_encoder  # noqa: E402
from vldrive.synthetic import synthetic_sensors  # noqa: E402


def cpu_ms(fn) -> float:
    t = time.process_time()
    fn()
    return (time.process_time() - t) * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reps", type=int, default=9)
    p.add_argument("--batches", default="1,4,16")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "encoder"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    rows = []
    for dt in ("fp32", "bf16"):
        model, _ = load_checkpoint(default_checkpoint(), dtype=dt)
        enc = model.encoder.eval()
        fast = build_fast_encoder(enc)
        for B in [int(b) for b in a.batches.split(",")]:
            x = synthetic_sensors(model.cfg.encoder, B, speed=3.0, points=20000,
                                  generator=torch.Generator().manual_seed(B))
            with torch.inference_mode():
                ref, out = enc(x), fast(x)
                for _ in range(2):
                    enc(x), fast(x)
                te, tf = [], []
                for _ in range(a.reps):
                    te.append(cpu_ms(lambda: enc(x)) / B)
                    tf.append(cpu_ms(lambda: fast(x)) / B)
                dtype = enc.query_embed.dtype
                stages = {}
                for name, fn in (
                        ("cameras", lambda: enc._views(x, dtype, "cpu", None, fast._camera)),
                        ("pillars", lambda: fast.lidar.pillars(x["lidar"], x["num_points"], dtype)),
                        ("lidar", lambda: fast.lidar(x["lidar"], x["num_points"], dtype))):
                    fn()
                    stages[name] = min(cpu_ms(fn) for _ in range(a.reps)) / B
            diff = (ref.float() - out.float()).abs().max().item()
            rows.append({"dtype": dt, "batch": B, "eager_min": min(te), "eager_med": float(np.median(te)),
                         "fast_min": min(tf), "fast_med": float(np.median(tf)),
                         "speedup_min": min(te) / min(tf), "max_abs_diff": diff,
                         "ref_max": ref.abs().max().item(), **{f"fast_{k}": v for k, v in stages.items()}})
            r = rows[-1]
            print(f"{dt} B={B:2d}: eager {r['eager_min']:6.2f} fast {r['fast_min']:6.2f} ms/frame "
                  f"(x{r['speedup_min']:.2f}) diff {diff:.1e}  cams {stages['cameras']:.2f} "
                  f"pillars {stages['pillars']:.2f} lidar {stages['lidar']:.2f}", flush=True)
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join([".venv/bin/python bench/encoder.py", *(argv or sys.argv[1:])]),
            "machine": f"{platform.machine()}, torch {torch.__version__}", "threads": a.threads}
    Path(a.out + ".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    L = ["# Encoder: inference fast path vs eager (shipped checkpoint)", "",
         f"- {meta['date']}, `{meta['command']}`, {meta['machine']}, {a.threads} torch thread(s)",
         "- CPU ms per frame, min (median) over interleaved repetitions; stages are the fast "
         "path's (cameras = all five views through the packed ResNet; lidar includes pillars)", "",
         "| dtype | batch | eager ms/frame | fast ms/frame | speed-up | max abs diff (max abs value) "
         "| cameras | pillars | lidar |",
         "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['dtype']} | {r['batch']} | {r['eager_min']:.2f} ({r['eager_med']:.2f}) | "
                 f"{r['fast_min']:.2f} ({r['fast_med']:.2f}) | ×{r['speedup_min']:.2f} | "
                 f"{r['max_abs_diff']:.1e} ({r['ref_max']:.1f}) | {r['fast_cameras']:.2f} | "
                 f"{r['fast_pillars']:.2f} | {r['fast_lidar']:.2f} |")
    Path(a.out + ".md").write_text("\n".join(L) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
