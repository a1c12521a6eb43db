#!/usr/bin/env python
"""What a DAgger round costs: `vldrive collect --policy-checkpoint` against the expert alone,
and the served policy's dtype and threads.

A DAgger round (the model drives, the expert labels every frame and takes over off the route)
is what gave issue 14 its roundabout exits, and the round is what `make model` would have to
fit into its 90 minutes. Each configuration below runs `vldrive collect` as its own process
(as `make model` would: start-up and model loading included) on the same routes, one after
another, nothing else running:

* ``expert``: no policy — the expert drives (noise 0): what the simulator, the sensors' render
  and the writer cost alone;
* ``policy fp32 ×T`` / ``policy bf16 ×T``: ``--policy-checkpoint`` served in-process in that
  dtype with T engine threads (``--policy-dtype``, ``--policy-threads``).

Reported per configuration: wall seconds, ms per frame, the share of frames the policy drove
and its takeovers (bf16 changes which states are visited, never the labels: the expert labels
every frame), and the extra ms a frame the policy costs over the expert alone. The machine's
matmul peak (2048³, fp32 / bf16) is measured in the same run for scale.

Usage: .venv/bin/python bench/dagger_cost.py [--checkpoint DIR] [--scenarios S,…]
       [--routes 2] [--seed 7900] [--workers 2]  →  bench/results/dagger_cost.md / .json
Run it alone: a second busy process halves 2-thread torch.
"""
from __future__ import annotations

import argparse
import datetime
import glob
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

CONFIGS = {                      # name → extra `vldrive collect` arguments (policy: dtype, threads)
    "expert": None,
    "policy fp32 ×1": ("fp32", 1),
    "policy bf16 ×1": ("bf16", 1),
    "policy bf16 ×2": ("bf16", 2),
}


def run_config(name: str, policy, a, out: str) -> dict:
    cmd = [sys.executable, "-m", "apps.cli", "collect", "--out", out, "--scenarios", a.scenarios,
           "--routes", str(a.routes), "--seed", str(a.seed), "--noise", "0",
           "--workers", str(a.workers), "--quiet"]
    if policy is not None:
        cmd += ["--policy-checkpoint", a.checkpoint, "--policy-dtype", policy[0],
                "--policy-threads", str(policy[1])]
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    t = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, env=env, check=True)
    wall = time.perf_counter() - t
    frames = policy_frames = takeovers = routes = 0
    for f in sorted(glob.glob(os.path.join(out, "*", "*", "collect_entries.json"))):
        rec = json.load(open(f))
        frames += int(rec["n_frames"])
        policy_frames += int(rec.get("policy_frames", 0))
        takeovers += int(rec.get("takeovers", 0))
        routes += 1
    return {"config": name, "cmd": " ".join(cmd[2:]), "wall_s": round(wall, 2),
            "frames": frames, "ms_per_frame": round(1e3 * wall / max(frames, 1), 2),
            "policy_share": round(policy_frames / max(frames, 1), 3), "takeovers": takeovers,
            "routes": routes}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="the policy (default: the default checkpoint)")
    p.add_argument("--scenarios", default="highway-follow,racetrack-follow")
    p.add_argument("--routes", type=int, default=2, help="routes per scenario")
    p.add_argument("--seed", type=int, default=7900, help="first route seed (training range)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "dagger_cost"))
    a = p.parse_args()
    from vldrive.config import default_checkpoint
    a.checkpoint = a.checkpoint or str(default_checkpoint())

    import torch
    from model_step import machine_numbers
    torch.set_num_threads(os.cpu_count() or 1)
    m = machine_numbers()
    peak_bf, peak_fp = m["matmul_2048_bf16_gflops"], m["matmul_2048_fp32_gflops"]

    rows = []
    tmp = tempfile.mkdtemp(prefix="dagger_cost_")
    try:
        for i, (name, policy) in enumerate(CONFIGS.items()):
            rows.append(run_config(name, policy, a, os.path.join(tmp, str(i))))
            print(f"[dagger_cost] {rows[-1]}", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]["ms_per_frame"]
    for r in rows:
        r["policy_ms_per_frame"] = round(r["ms_per_frame"] - base, 2)
    ref = next(r for r in rows if r["config"] == "policy fp32 ×1")

    res = {"date": datetime.date.today().isoformat(), "machine": platform.machine(),
           "cores": os.cpu_count(), "torch": torch.__version__, "checkpoint": a.checkpoint,
           "scenarios": a.scenarios, "routes_per_scenario": a.routes, "seed": a.seed,
           "workers": a.workers, "peaks_gflops": {"bf16": peak_bf, "fp32": peak_fp},
           "rows": rows}
    L = ["# DAgger round cost: `vldrive collect --policy-checkpoint` (bench/dagger_cost.py)", "",
         f"- {res['date']}, {res['machine']}, {res['cores']} cores, torch {res['torch']}; "
         f"policy `{a.checkpoint}`; {a.scenarios}, {a.routes} routes each from seed {a.seed}, "
         f"`--workers {a.workers}`, noise 0; each row its own `vldrive collect` process "
         "(start-up and model loading included), one after another",
         f"- machine peak (2048³ matmul, {os.cpu_count()} threads): bf16 {peak_bf:.0f} GFLOP/s, "
         f"fp32 {peak_fp:.0f} GFLOP/s", "",
         "| config | wall s | frames | ms / frame | policy's ms / frame over the expert's | "
         "× vs policy fp32 ×1 | frames the policy drove | takeovers |",
         "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        speed = "–" if r["config"] == "expert" else f"{ref['ms_per_frame'] / r['ms_per_frame']:.2f}"
        share = "–" if r["config"] == "expert" else f"{100 * r['policy_share']:.0f}%"
        L.append(f"| {r['config']} | {r['wall_s']:.1f} | {r['frames']} | {r['ms_per_frame']:.1f} "
                 f"| {r['policy_ms_per_frame']:.1f} | {speed} | {share} | "
                 f"{r['takeovers'] if r['config'] != 'expert' else '–'} |")
    L += ["", "Commands (`vldrive …`):", ""] + [f"- {r['config']}: `{r['cmd']}`" for r in rows]
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out + ".json").write_text(json.dumps(res, indent=1))
    Path(a.out + ".md").write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
