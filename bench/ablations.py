"""The paper's Table 3 in closed loop: the full model and each ablation (w/o CCDP, w/o MEFA,
w/o DDIA; vldrive.config.ABLATIONS) trained with the same data and recipe — the LM stage on the
same frozen encoder, through the same feature cache — and driven on the same held-out suite
seeds → bench/results/ablations.{md,json}.

    .venv/bin/python bench/ablations.py --data .cache/model/data \\
        --encoder .cache/model/encoder/model [--work .cache/ablations] [--recipe mini-lm] \\
        [--steps N] [--variants full ccdp mefa ddia] [--splits tiny short] [--seeds 3 4 5] \\
        [--train-args "--instruction-weight 0.5"] [--train-seeds 0 1 2] [--jobs 2]
        [--jobs-while-training 1] [--report-only]

Each closed-loop run is its own `vldrive eval --json` process on one torch thread; while a
row trains, --jobs-while-training runs of the rows already trained go on beside it. A row's
run copied into --work from elsewhere (a candidate trained by the same command) is reused and
named as such in the report. Resumable: a variant whose model is already exported is not trained again, an evaluation
already in the JSON is not driven again (run it again after an interruption). w/o DDIA is
plain causal attention: it has no cache that stays exact as frames leave the window, so it is
served as LMDrive serves its LLM, the window's sequence run again at every step
(VLDrive._causal_last_hidden) — slower per step, the same closed loop.

--train-seeds trains every variant once per training seed (the run of seed 0 in WORK/VARIANT,
of seed N in WORK/VARIANT-sN) and pools them: one training run's closed loop moved by 14–24 DS
with its seed alone (issue 14), so a row is the mean ± std over training seeds of each run's
mean over the suite seeds, with every run's own mean beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


# paper Table 3 (LangAuto, mean ± std of 3 runs): DS, RC, IS
PAPER = {"full": (39.8, 49.1, 0.83), "ccdp": (35.5, 45.3, 0.78), "mefa": (35.9, 46.9, 0.81),
         "ddia": (36.3, 47.0, 0.81)}
LABEL = {"full": "VLDrive (full)", "ccdp": "w/o CCDP", "mefa": "w/o MEFA", "ddia": "w/o DDIA"}


def run_name(v: str, train_seed: int) -> str:
    """The work directory (and results key) of variant v trained with seed train_seed: seed 0
    keeps the variant's bare name, so the runs of a single-seed table are reused as they are."""
    return v if train_seed == 0 else f"{v}-s{train_seed}"


def runs_of(args, v: str) -> list[str]:
    return [run_name(v, t) for t in args.train_seeds]


def train_cmd(args, run: str) -> list[str]:
    v, _, ts = run.partition("-s")
    cmd = [sys.executable, "-m", "apps.cli", "train", "--recipe", args.recipe, "--data",
           args.data, "--out", os.path.join(args.work, run), "--seed", ts or "0", "--init",
           args.encoder, "--no-progress", *shlex.split(args.train_args)]
    if v != "full":
        cmd += ["--ablate", v]
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    if args.train_threads:
        cmd += ["--threads", str(args.train_threads)]
    return cmd


def model_of(args, v: str) -> str | None:
    model = os.path.join(args.work, v, "model")
    return model if os.path.isfile(os.path.join(model, "config.json")) else None


def eval_cmd(args, split: str, seed: int, model: str | None) -> list[str]:
    """One closed-loop run as its own process (one torch thread: two of them in parallel use
    the two cores better than one run on two threads, evaluate.DEFAULT_THREADS)."""
    cmd = [sys.executable, "-m", "apps.cli", "eval", "--split", split, "--seed", str(seed),
           "--json", "--no-floor", "--threads", "1"]
    return cmd + (["--checkpoint", model, "--no-expert"] if model else ["--no-model"])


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


def _ratio(res: dict, sp: str, s: str, r: dict):
    ex = res.get("expert", {}).get(sp, {}).get(s)
    return r["model"]["ds"] / ex["ds"] if ex and ex["ds"] > 0 else None


def _match(rows: list[dict], key: str) -> str:
    """Pooled over seeds: the share of junction routes left as instructed."""
    n = sum(r["model"].get(key.replace("match", "routes"), 0) for r in rows)
    if not n:
        return "–"
    hit = sum(r["model"][key] * r["model"][key.replace("match", "routes")] for r in rows
              if r["model"].get(key) is not None)
    return f"{hit / n:.0%} ({round(hit)}/{n})"


def _run_rows(res: dict, run: str, sp: str, seeds: list) -> tuple[list[str], list[dict]]:
    by_seed = res.get("eval", {}).get(run, {}).get(sp, {})
    got = [str(s) for s in seeds if str(s) in by_seed]
    return got, [by_seed[s] for s in got]


def _pooled(per_run: list[list[float | None]]) -> str:
    """One training seed: mean ± std over the suite seeds. Several: mean ± std over training
    seeds of each run's mean over the suite seeds (the spread a recipe is read against)."""
    per_run = [[x for x in xs if x is not None] for xs in per_run]
    per_run = [xs for xs in per_run if xs]
    if len(per_run) <= 1:
        return _ms(per_run[0] if per_run else [])
    return _ms([statistics.mean(xs) for xs in per_run])


def report(args, res: dict) -> str:
    first = run_name("full", args.train_seeds[0])
    full_cmd = " ".join(train_cmd(args, first)[1:]).replace(
        f"--out {os.path.join(args.work, first)} ", "")
    multi = len(args.train_seeds) > 1
    over = (f"training seeds {', '.join(map(str, args.train_seeds))} (mean ± std over training "
            f"seeds of each run's mean over suite seeds {', '.join(map(str, args.seeds))}; each "
            f"run's own mean in the next column" if multi else
            f"suite seeds {', '.join(map(str, args.seeds))} (mean ± std over seeds")
    lines = [f"# {getattr(args, 'title', None) or 'Ablations in closed loop (paper Table 3)'}\n",
             f"Produced by `python bench/ablations.py {shlex.join(res.get('argv', sys.argv[1:]))}` on "
             f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}: the "
             f"LM stage (recipe `{args.recipe}`{f', {args.steps} steps' if args.steps else ''}"
             f"{f', `{args.train_args}`' if args.train_args else ''}) "
             f"on the frozen encoder `{args.encoder}`, same data and "
             f"{'training seeds' if multi else 'seed'} for every row "
             f"(`python {full_cmd} [--ablate ccdp|mefa|ddia]`"
             f"{', `--seed N` for training seed N' if multi else ''}); "
             f"{over}; match rates and counts pooled over all runs and seeds). Expert DS is the "
             f"same simulator's reference driver on the same routes.\n"]
    runs = {v: runs_of(args, v) for v in args.variants}
    for v in args.variants:  # a run reused from elsewhere (same command, another --out)
        for run in runs[v]:
            tj = os.path.join(args.work, run, "ckpt", "trainer.json")
            if not os.path.isfile(tj):
                continue
            with open(tj) as f:
                c = json.load(f)["config"]
            which = f" (training seed {c['seed']})" if multi else ""
            if os.path.normpath(c["out"]) != os.path.normpath(os.path.join(args.work, run)):
                lines.append(f"{LABEL[v]}{which}: "
                             f"the run `{c['out']}` (copied in; its recorded "
                             f"configuration: {c['steps']} steps, init `{c['init']}`, "
                             f"ablate `{c['ablate'] or 'none'}`, instruction weight "
                             f"{c.get('instruction_weight', 0.0)}, seed {c['seed']}).\n")
    means: dict[str, float] = {}
    for sp in args.splits:
        lines += [f"\n## {sp} split\n",
                  "| variant | DS |" + (" DS per training seed |" if multi else "") +
                  " RC | IS | model / expert DS | completed | collisions | "
                  "turn match | exit match | end flag fired (mid-manoeuvre) | "
                  "val waypoint L1 (m) | kept ratio | paper DS / RC / IS |",
                  "|---|---:|" + ("---:|" if multi else "") +
                  "---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for v in args.variants:
            vals = [res.get("val", {}).get(run, {}) for run in runs[v]]
            per = [(run, *_run_rows(res, run, sp, args.seeds)) for run in runs[v]]
            rows = [r for _, _, rs in per for r in rs]
            pd = PAPER.get(v)
            paper = f"{pd[0]} / {pd[1]} / {pd[2]}" if pd else "–"
            l1 = [x["waypoint_l1"] for x in vals if "waypoint_l1" in x]
            kept = [x["kept_ratio"] for x in vals if "kept_ratio" in x]
            vl = f"{statistics.mean(l1):.3f}" if l1 else "–"
            kr = f"{statistics.mean(kept):.2f}" if kept else "–"
            if not rows:
                lines.append(f"| {LABEL[v]} | not run |" + (" |" if multi else "") +
                             f" | | | | | | | | {vl} | {kr} | {paper} |")
                continue
            short = [f"{run} (seeds {', '.join(got)} only)" if got else f"{run} (not run)"
                     for run, got, _ in per if len(got) != len(args.seeds)]
            done = f" ({'; '.join(short)})" if short else ""
            ds = [[r["model"]["ds"] for r in rs] for _, _, rs in per]
            means[f"{v}/{sp}"] = statistics.mean(statistics.mean(xs) for xs in ds if xs)
            each = " / ".join(f"{statistics.mean(xs):.1f}" if xs else "–" for xs in ds)
            lines.append(
                f"| {LABEL[v]}{done} | {_pooled(ds)} |" + (f" {each} |" if multi else "") +
                f" {_pooled([[r['model']['rc'] for r in rs] for _, _, rs in per])} | "
                f"{_pooled([[r['model']['is'] for r in rs] for _, _, rs in per])} | "
                f"{_pooled([[_ratio(res, sp, s, r) for s, r in zip(got, rs)] for _, got, rs in per])} | "
                f"{sum(r['model']['completed'] for r in rows)}/"
                f"{sum(r['model']['routes'] for r in rows)} | "
                f"{sum(r['model']['collisions'] for r in rows)} | "
                f"{_match(rows, 'turn_match')} | {_match(rows, 'exit_match')} | "
                f"{sum(r['model'].get('end_fired', 0) for r in rows)} "
                f"({sum(r['model'].get('end_fired_mid_manoeuvre', 0) for r in rows)}) | "
                f"{vl} | {kr} | {paper} |")
        order = sorted((v for v in args.variants if f"{v}/{sp}" in means),
                       key=lambda v: -means[f"{v}/{sp}"])
        if order:
            lines.append(f"\nOrdering by DS here: {' > '.join(LABEL[v] for v in order)}; "
                         f"the paper's: {' > '.join(LABEL[v] for v in sorted(PAPER, key=lambda v: -PAPER[v][0]))}.")
            all_rows = {v: [r for run in runs[v] for r in _run_rows(res, run, sp, args.seeds)[1]]
                        for v in order}
            scen = sorted({k for v in order for r in all_rows[v]
                           for k in r["model"].get("by_scenario", {})})
            if scen:
                lines += [f"\nDS by scenario (mean over {'runs and ' if multi else ''}seeds):\n",
                          "| variant | " + " | ".join(scen) + " |",
                          "|---|" + "---:|" * len(scen)]
                def cells(rows):
                    out = []
                    for k in scen:
                        xs = [r["model"]["by_scenario"][k]["ds"] for r in rows
                              if k in r["model"].get("by_scenario", {})]
                        out.append(f"{statistics.mean(xs):.1f}" if xs else "–")
                    return " | ".join(out)
                for v in order:
                    lines.append(f"| {LABEL[v]} | {cells(all_rows[v])} |")
                    # where the training seed moves the driving: each run's own row
                    for run, ts in (zip(runs[v], args.train_seeds) if multi else ()):
                        rows = _run_rows(res, run, sp, args.seeds)[1]
                        if rows:
                            lines.append(f"| · training seed {ts} | {cells(rows)} |")
    if getattr(args, "notes", None) and os.path.isfile(args.notes):
        with open(args.notes) as f:
            lines += ["", f.read()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--encoder", required=True, help="the encoder stage's checkpoint")
    p.add_argument("--work", default=os.path.join(ROOT, ".cache", "ablations"))
    p.add_argument("--recipe", default="mini-lm")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--train-args", default="",
                   help="more `vldrive train` options, the same for every variant "
                        "(e.g. \"--instruction-weight 0.5\")")
    p.add_argument("--train-threads", type=int, default=0,
                   help="torch threads of the training runs (0: the recipe's)")
    p.add_argument("--jobs", type=int, default=2, help="closed-loop runs in parallel")
    p.add_argument("--jobs-while-training", type=int, default=1,
                   help="closed-loop runs in parallel beside a training run")
    p.add_argument("--variants", nargs="+", default=["full", "ccdp", "mefa", "ddia"],
                   choices=list(PAPER))
    p.add_argument("--splits", nargs="+", default=["tiny", "short"])
    p.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5])
    p.add_argument("--train-seeds", type=int, nargs="+", default=[0],
                   help="train every variant once per seed and pool the runs (seed 0 in "
                        "WORK/VARIANT, seed N in WORK/VARIANT-sN)")
    p.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "ablations"))
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the report from the work directory's results; run nothing")
    p.add_argument("--title", default=None,
                   help="the report's heading (default: the paper's Table 3)")
    p.add_argument("--notes", default=None,
                   help="a markdown file appended to the report (a reading of it)")
    args = p.parse_args(argv)
    if len(set(args.train_seeds)) != len(args.train_seeds) or min(args.train_seeds) < 0:
        p.error(f"--train-seeds: distinct seeds >= 0, got {args.train_seeds}")
    os.makedirs(args.work, exist_ok=True)
    state_path = os.path.join(args.work, "ablations.json")
    res = json.load(open(state_path)) if os.path.isfile(state_path) else {}

    if args.report_only:
        with open(args.out + ".md", "w") as f:
            f.write(report(args, res))
        print(f"wrote {args.out}.md")
        return 0

    res["argv"] = sys.argv[1:] if argv is None else list(argv)

    def save():
        with open(state_path, "w") as f:
            json.dump(res, f, indent=1)
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out + ".json", "w") as f:
            json.dump(res, f, indent=1)
        with open(args.out + ".md", "w") as f:
            f.write(report(args, res))

    # Training runs one variant at a time in the background while the closed-loop runs of the
    # variants already trained (and the expert's, once per split and seed) fill the other
    # slots: --jobs-while-training of them beside a training run, --jobs once it is done.
    all_runs = [r for v in args.variants for r in runs_of(args, v)]
    to_train = [r for r in all_runs if model_of(args, r) is None]
    training: tuple[str, subprocess.Popen] | None = None
    running: dict[tuple, subprocess.Popen] = {}
    failed: list[str] = []

    def pending() -> list[tuple]:
        todo = [("expert", sp, s) for sp in args.splits for s in args.seeds
                if str(s) not in res.get("expert", {}).get(sp, {})]
        todo += [(v, sp, s) for v in all_runs if model_of(args, v) and
                 (not training or training[0] != v)
                 for sp in args.splits for s in args.seeds
                 if str(s) not in res.get("eval", {}).get(v, {}).get(sp, {})]
        return [j for j in todo if j not in running and "/".join(map(str, j)) not in failed]

    def finish(job, proc):
        v, sp, s = job
        out, err = proc.communicate()
        if proc.returncode != 0:
            failed.append("/".join(map(str, job)))
            print(f"[ablations] {job} failed (rc {proc.returncode}):\n{err[-2000:]}", flush=True)
            return
        r = json.loads(out)[sp]
        if v == "expert":
            res.setdefault("expert", {}).setdefault(sp, {})[str(s)] = r["expert"]
        else:
            res.setdefault("eval", {}).setdefault(v, {}).setdefault(sp, {})[str(s)] = \
                {"model": r["model"]}
            print(f"[ablations] {v} {sp} seed {s}: DS {r['model']['ds']:.1f}", flush=True)
        save()

    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    for v in all_runs:
        if model_of(args, v):
            res.setdefault("val", {})[v] = val_of(args, v)
    save()
    while True:
        if training and training[1].poll() is not None:
            v, proc = training
            if proc.returncode != 0:
                raise SystemExit(f"[ablations] training {v} failed (rc {proc.returncode})")
            print(f"[ablations] {v}: trained", flush=True)
            res.setdefault("val", {})[v] = val_of(args, v)
            save()
            training = None
        if training is None and to_train:
            v = to_train.pop(0)
            cmd = train_cmd(args, v)
            print("[ablations]", " ".join(cmd), flush=True)
            training = (v, subprocess.Popen(cmd, cwd=ROOT, env=env))
        for job, proc in list(running.items()):
            if proc.poll() is not None:
                del running[job]
                finish(job, proc)
        slots = (args.jobs_while_training if training else args.jobs) - len(running)
        for job in pending()[:max(slots, 0)]:
            v, sp, s = job
            model = None if v == "expert" else model_of(args, v)
            running[job] = subprocess.Popen(eval_cmd(args, sp, s, model), cwd=ROOT, env=env,
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                            text=True)
        if not training and not running and not pending():
            break
        time.sleep(2.0)
    save()
    if failed:
        print(f"[ablations] failed: {', '.join(failed)} (run again to retry)", flush=True)
    print(f"wrote {args.out}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
