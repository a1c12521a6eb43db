"""Closed-loop evaluation of a checkpoint → bench/results/closed_loop.{md,json}.

Runs `apps.evaluate.evaluate` (the held-out route suite, expert ceiling, model, empty-
instruction floor) for each requested split and suite seed, prints the paper-shaped table per
seed and writes them, with the exact commands that reproduce each, to the results file.

    .venv/bin/python bench/closed_loop.py [--checkpoint DIR] [--split tiny] [--seeds 0 1 2]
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--split", default="tiny")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--routes", type=int, default=None)
    p.add_argument("--out", default=os.path.join(HERE, "results", "closed_loop"))
    p.add_argument("--notes", default=None, help="a markdown file appended to the report")
    args = p.parse_args(argv)
    results = {}
    blocks = []
    for s in args.seeds:
        t0 = time.perf_counter()
        r = evaluate(checkpoint=args.checkpoint, split=args.split, seed=s, routes=args.routes)
        table = format_table(r)
        print(table, flush=True)
        results[str(s)] = r
        cmd = (f"vldrive eval --split {args.split} --seed {s}"
               + (f" --checkpoint {args.checkpoint}" if args.checkpoint else "")
               + (f" --routes {args.routes}" if args.routes else ""))
        blocks.append(f"### suite seed {s} ({time.perf_counter() - t0:.0f} s)\n\n"
                      f"`{cmd}`\n\n```\n{table}\n```\n")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(results, f, indent=1, default=str)
    head = (f"# Closed-loop evaluation ({args.split} split)\n\n"
            f"Produced by `python bench/closed_loop.py --split {args.split} --seeds "
            f"{' '.join(map(str, args.seeds))}`"
            + (f" --checkpoint {args.checkpoint}" if args.checkpoint else "")
            + f" on {platform.machine()}, {os.cpu_count()} cores, "
              f"{time.strftime('%Y-%m-%d')}. Route seeds are held out from training "
              "(training uses seeds < 10000, the suite 100000 + 1000·S + k).\n\n")
    notes = ""
    if args.notes and os.path.isfile(args.notes):
        with open(args.notes) as f:
            notes = "\n" + f.read()
    with open(args.out + ".md", "w") as f:
        f.write(head + "\n".join(blocks) + notes)
    print(f"wrote {args.out}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
