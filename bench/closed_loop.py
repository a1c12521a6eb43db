"""Closed-loop evaluation of a checkpoint on held-out suite seeds → a results table with the
issue's targets (bench/results/closed_loop.{md,json} by default).

Runs `apps.evaluate.evaluate` (the route suite: expert ceiling, model, empty-instruction floor)
for each split and suite seed, prints the paper-shaped table of each, and writes them with the
exact commands that reproduce each and a summary against the targets: model / expert DS per
split (tiny >= 0.95, short >= 0.85, long >= 0.6), roundabout exits 2 / 3 taken as instructed
(>= 80 %), junction collisions (intersection and roundabout routes) against a baseline run
(--baseline: at most half), the floor below the model, and where the end flag fired.
The JSON is rewritten after every (split, seed), so a run cut short keeps what it finished.

    .venv/bin/python bench/closed_loop.py [--checkpoint DIR] [--splits tiny short long]
        [--seeds 3 4 5] [--floor-splits tiny] [--no-expert] [--baseline OLD.json]
        [--out bench/results/closed_loop] [--notes NOTES.md] [--title TEXT] [--threads T]
    .venv/bin/python bench/closed_loop.py --merge A.json B.json … [--baseline OLD.json] --out …
(--merge also takes `vldrive eval --json` outputs as they are, one suite seed each.)
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from apps.evaluate import evaluate, format_table  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TARGETS = {"tiny": 0.95, "short": 0.85, "long": 0.6}
JUNCTION = ("intersection-", "roundabout-")


def junction_collisions(m: dict) -> int:
    return sum(v["collisions"] for n, v in m.get("by_scenario", {}).items()
               if n.startswith(JUNCTION))


def summary(results: dict, baseline: dict | None) -> str:
    """results {split: {seed: evaluate()[split]}} → the markdown summary against the targets."""
    lines = ["| split | suite seed | model DS | expert DS | model / expert (baseline's) | target | floor DS "
             "| exit match (routes) | junction collisions | baseline's | end flag fired "
             "(≤ 10 m of the end / mid-manoeuvre) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    verdicts = []
    for sp, by_seed in results.items():
        ratios, exits, coll, base_coll = [], [], 0, 0
        for seed, r in by_seed.items():
            m, e, f = r.get("model"), r.get("expert"), r.get("floor")
            if m is None:
                continue
            ratio = r.get("model_ds_over_expert")
            if ratio is not None:
                ratios.append(ratio)
            em = m.get("exit_match")
            if em is not None:
                exits.append((em, m["exit_routes"]))
            jc = junction_collisions(m)
            coll += jc
            b = (baseline or {}).get(sp, {}).get(seed, {}).get("model")
            bc = junction_collisions(b) if b else None
            b_ratio = (baseline or {}).get(sp, {}).get(seed, {}).get("model_ds_over_expert")
            base_coll += bc or 0
            cells = [sp, seed, f"{m['ds']:.1f}", f"{e['ds']:.1f}" if e else "–",
                     (f"{ratio:.2f}" if ratio is not None else "–")
                     + (f" ({b_ratio:.2f})" if b_ratio is not None else ""),
                     f"{TARGETS.get(sp, float('nan')):.2f}", f"{f['ds']:.1f}" if f else "–",
                     f"{em:.0%} ({m['exit_routes']})" if em is not None else "–",
                     str(jc), str(bc) if bc is not None else "–",
                     f"{m.get('end_fired', 0)} ({m.get('end_fired_near_end', 0)} / "
                     f"{m.get('end_fired_mid_manoeuvre', 0)})"]
            lines.append("| " + " | ".join(map(str, cells)) + " |")
        if ratios:
            mean = sum(ratios) / len(ratios)
            ok = min(ratios) >= TARGETS.get(sp, 0.0)
            verdicts.append(f"- **{sp}: model / expert DS {mean:.2f} mean "
                            f"({', '.join(f'{x:.2f}' for x in ratios)}), target "
                            f"{TARGETS.get(sp, float('nan')):.2f}: {'met' if ok else 'NOT met'}**")
        if exits:
            n = sum(k for _, k in exits)
            rate = sum(v * k for v, k in exits) / max(n, 1)
            verdicts.append(f"- {sp}: roundabout exit taken as instructed on {rate:.0%} of "
                            f"{n} routes (target ≥ 80 %: {'met' if rate >= 0.8 else 'NOT met'})")
        if baseline and sp in baseline:
            verdicts.append(f"- {sp}: junction collisions {coll}, baseline {base_coll} "
                            f"(target ≤ half: "
                            f"{'met' if coll <= base_coll / 2 else 'NOT met'})")
    return "\n".join(lines) + "\n\n" + "\n".join(verdicts) + "\n"


def _from_eval_json(run: dict) -> dict:
    """A `vldrive eval --json` output (one suite seed, its splits, "meta") → this script's own
    JSON shape, so --merge takes runs driven by `vldrive eval` directly (e.g. the ablations')."""
    m = run["meta"]
    seed = str(m["seed"])
    splits = [k for k in run if k != "meta"]
    drivers = m.get("drivers") or []
    cmd_tail = ((f" --checkpoint {m['checkpoint']}" if m.get("checkpoint") else "")
                + ("" if "floor" in drivers else " --no-floor")
                + ("" if "expert" in drivers else " --no-expert"))
    table = format_table(run)
    out = {"commands": [], "results": {}, "blocks": {}}
    for sp in splits:
        cmd = f"vldrive eval --split {sp} --seed {seed}{cmd_tail} --json"
        out["commands"].append(cmd)
        out["results"].setdefault(sp, {})[seed] = run[sp]
        out["blocks"].setdefault(sp, {})[seed] = (
            f"### {sp}, suite seed {seed} ({m.get('wall_s', 0):.0f} s)\n\n`{cmd}`\n\n"
            f"```\n{table}\n```\n")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--splits", nargs="+", default=["tiny", "short", "long"])
    p.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5])
    p.add_argument("--floor-splits", nargs="*", default=["tiny"],
                   help="splits on which the empty-instruction floor is driven too")
    p.add_argument("--no-expert", action="store_true", help="skip the expert ceiling")
    p.add_argument("--routes", type=int, default=None)
    p.add_argument("--baseline", default=None,
                   help="a previous run's JSON (another checkpoint on the same seeds)")
    p.add_argument("--out", default=os.path.join(HERE, "results", "closed_loop"))
    p.add_argument("--notes", default=None, help="a markdown file appended to the report")
    p.add_argument("--title", default="Closed-loop evaluation")
    p.add_argument("--threads", type=int, default=None, help="the in-process engine's threads")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="drive nothing: merge these runs' JSONs (e.g. one process per seed) "
                        "into --out")
    args = p.parse_args(argv)
    baseline = None
    if args.baseline:
        with open(args.baseline) as f:
            baseline = json.load(f).get("results")
    results: dict = {}
    blocks: dict = {}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    argv_text = " ".join(argv if argv is not None else sys.argv[1:])
    commands = [argv_text]

    def save_json():
        with open(args.out + ".json", "w") as f:
            json.dump({"argv": argv_text, "commands": commands, "checkpoint": args.checkpoint,
                       "results": results, "blocks": blocks}, f, indent=1, default=str)

    if args.merge:
        commands = []
        for path in args.merge:
            with open(path) as f:
                run = json.load(f)
            if "results" not in run and "meta" in run:
                run = _from_eval_json(run)
            commands += run.get("commands", [run.get("argv", "")])
            for sp, by_seed in run["results"].items():
                results.setdefault(sp, {}).update(by_seed)
                blocks.setdefault(sp, {}).update(run.get("blocks", {}).get(sp, {}))
    else:
        for sp in args.splits:
            for s in args.seeds:
                t0 = time.perf_counter()
                floor = sp in args.floor_splits
                r = evaluate(checkpoint=args.checkpoint, split=sp, seed=s, routes=args.routes,
                             floor=floor, expert=not args.no_expert, threads=args.threads)
                table = format_table(r)
                print(table, flush=True)
                results.setdefault(sp, {})[str(s)] = r[sp]
                cmd = (f"vldrive eval --split {sp} --seed {s}"
                       + (f" --checkpoint {args.checkpoint}" if args.checkpoint else "")
                       + (f" --routes {args.routes}" if args.routes else "")
                       + ("" if floor else " --no-floor")
                       + (" --no-expert" if args.no_expert else ""))
                blocks.setdefault(sp, {})[str(s)] = (
                    f"### {sp}, suite seed {s} ({time.perf_counter() - t0:.0f} s)\n\n"
                    f"`{cmd}`\n\n```\n{table}\n```\n")
                save_json()
    order = [sp for sp in ("tiny", "short", "long") if sp in results] + \
        [sp for sp in results if sp not in ("tiny", "short", "long")]
    results = {sp: dict(sorted(results[sp].items(), key=lambda kv: int(kv[0]))) for sp in order}
    save_json()
    runs = "; ".join(f"`{c}`" if c.startswith("vldrive ") else f"`python bench/closed_loop.py {c}`"
                     for c in commands)
    head = (f"# {args.title}\n\n"
            f"Produced by {runs} on {platform.machine()}, "
            f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}. Route seeds are held out from "
            "training (training uses seeds < 10000, the suite 100000 + 1000·S + k).\n\n"
            "## Against the targets\n\n" + summary(results, baseline) + "\n")
    notes = ""
    if args.notes and os.path.isfile(args.notes):
        with open(args.notes) as f:
            notes = "\n" + f.read()
    body = "\n".join(blocks.get(sp, {}).get(seed, "") for sp in results for seed in results[sp])
    with open(args.out + ".md", "w") as f:
        f.write(head + "## Per split and seed\n\n" + body + notes)
    print(f"wrote {args.out}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
