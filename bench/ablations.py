"""The paper's Table 3 in closed loop: the full model and each ablation (w/o CCDP, w/o MEFA,
w/o DDIA; vldrive.config.ABLATIONS) trained with the same data and recipe — the LM stage on the
same frozen encoder, through the same feature cache — and driven on the same held-out suite
seeds → bench/results/ablations.{md,json}.

    .venv/bin/python bench/ablations.py --data .cache/model/data \\
        --encoder .cache/model/encoder/model [--work .cache/ablations] [--recipe mini-lm] \\
        [--steps N] [--variants full ccdp mefa ddia] [--splits tiny short] [--seeds 3 4 5]

Resumable: a variant whose model is already exported is not trained again, an evaluation
already in the JSON is not driven again (run it again after an interruption). w/o DDIA is
plain causal attention: it has no cache that stays exact as frames leave the window, so it is
served as LMDrive serves its LLM, the window's sequence run again at every step
(VLDrive._causal_last_hidden) — slower per step, the same closed loop.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

from apps.evaluate import evaluate  # noqa: E402

# paper Table 3 (LangAuto, mean ± std of 3 runs): DS, RC, IS
PAPER = {"full": (39.8, 49.1, 0.83), "ccdp": (35.5, 45.3, 0.78), "mefa": (35.9, 46.9, 0.81),
         "ddia": (36.3, 47.0, 0.81)}
LABEL = {"full": "VLDrive (full)", "ccdp": "w/o CCDP", "mefa": "w/o MEFA", "ddia": "w/o DDIA"}


def train_variant(args, v: str) -> str:
    out = os.path.join(args.work, v)
    model = os.path.join(out, "model")
    if os.path.isfile(os.path.join(model, "config.json")):
        return model
    cmd = [sys.executable, "-m", "apps.cli", "train", "--recipe", args.recipe, "--data",
           args.data, "--out", out, "--seed", "0", "--init", args.encoder, "--no-progress"]
    if v != "full":
        cmd += ["--ablate", v]
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    print("[ablations]", " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, env=dict(os.environ, OMP_WAIT_POLICY="PASSIVE"))
    print(f"[ablations] {v}: trained in {time.perf_counter() - t0:.0f} s", flush=True)
    return model


def val_of(args, v: str) -> dict:
    with open(os.path.join(args.work, v, "history.json")) as f:
        return json.load(f)["val"][-1]


def _ms(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "–"
    sd = statistics.pstdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.mean(xs):.1f} ± {sd:.1f}" if max(xs) > 1.5 else \
        f"{statistics.mean(xs):.2f} ± {sd:.2f}"


def report(args, res: dict) -> str:
    lines = [f"# Ablations in closed loop (paper Table 3)\n",
             f"Produced by `python bench/ablations.py {' '.join(sys.argv[1:])}` on "
             f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}: the "
             f"LM stage (recipe `{args.recipe}`{f', {args.steps} steps' if args.steps else ''}) "
             f"on the frozen encoder `{args.encoder}`, same data and seed for every row; "
             f"suite seeds {', '.join(map(str, args.seeds))} (mean ± std over seeds).\n"]
    for sp in args.splits:
        lines += [f"\n## {sp} split\n",
                  "| variant | DS | RC | IS | model / expert DS | completed | collisions | "
                  "val waypoint L1 (m) | kept ratio | paper DS / RC / IS |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for v in args.variants:
            val = res.get("val", {}).get(v, {})
            rows = [res.get("eval", {}).get(v, {}).get(sp, {}).get(str(s)) for s in args.seeds]
            rows = [r for r in rows if r]
            pd = PAPER.get(v)
            paper = f"{pd[0]} / {pd[1]} / {pd[2]}" if pd else "–"
            vl = f"{val['waypoint_l1']:.3f}" if "waypoint_l1" in val else "–"
            kr = f"{val['kept_ratio']:.2f}" if "kept_ratio" in val else "–"
            if not rows:
                lines.append(f"| {LABEL[v]} | not run | | | | | | {vl} | {kr} | {paper} |")
                continue
            ds = [r["model"]["ds"] for r in rows]
            lines.append(
                f"| {LABEL[v]} | {_ms(ds)} | {_ms([r['model']['rc'] for r in rows])} | "
                f"{_ms([r['model']['is'] for r in rows])} | "
                f"{_ms([r.get('ratio') for r in rows])} | "
                f"{sum(r['model']['completed'] for r in rows)}/"
                f"{sum(r['model']['routes'] for r in rows)} | "
                f"{sum(r['model']['collisions'] for r in rows)} | {vl} | {kr} | {paper} |")
        order = sorted((v for v in args.variants if res.get("eval", {}).get(v, {}).get(sp)),
                       key=lambda v: -statistics.mean(
                           r["model"]["ds"] for r in res["eval"][v][sp].values()))
        if order:
            lines.append(f"\nOrdering by DS here: {' > '.join(LABEL[v] for v in order)}; "
                         f"the paper's: {' > '.join(LABEL[v] for v in sorted(PAPER, key=lambda v: -PAPER[v][0]))}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--encoder", required=True, help="the encoder stage's checkpoint")
    p.add_argument("--work", default=os.path.join(ROOT, ".cache", "ablations"))
    p.add_argument("--recipe", default="mini-lm")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--variants", nargs="+", default=["full", "ccdp", "mefa", "ddia"],
                   choices=list(PAPER))
    p.add_argument("--splits", nargs="+", default=["tiny", "short"])
    p.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5])
    p.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "ablations"))
    args = p.parse_args(argv)
    os.makedirs(args.work, exist_ok=True)
    state_path = os.path.join(args.work, "ablations.json")
    res = json.load(open(state_path)) if os.path.isfile(state_path) else {}

    def save():
        with open(state_path, "w") as f:
            json.dump(res, f, indent=1)
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out + ".json", "w") as f:
            json.dump(res, f, indent=1)
        with open(args.out + ".md", "w") as f:
            f.write(report(args, res))

    for v in args.variants:
        model = train_variant(args, v)
        res.setdefault("val", {})[v] = val_of(args, v)
        save()
        for sp in args.splits:
            for s in args.seeds:
                done = res.setdefault("eval", {}).setdefault(v, {}).setdefault(sp, {})
                if str(s) in done:
                    continue
                # the expert ceiling once per split and seed (it does not depend on the model)
                ex = res.setdefault("expert", {}).setdefault(sp, {}).get(str(s))
                r = evaluate(checkpoint=model, split=sp, seed=s, floor=False,
                             expert=ex is None, progress=False)[sp]
                if ex is None:
                    ex = res["expert"][sp][str(s)] = r["expert"]
                done[str(s)] = {"model": r["model"],
                                "ratio": r["model"]["ds"] / ex["ds"] if ex["ds"] > 0 else None}
                print(f"[ablations] {v} {sp} seed {s}: DS {r['model']['ds']:.1f}", flush=True)
                save()
    print(f"wrote {args.out}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
