"""Where a model's closed loop leaves the expert's plan: drive junction routes with a checkpoint
(in-process server, as `vldrive eval`) and, at every tick, also ask the simulator's expert for
its plan from the state the model put the car in → bench/results/<out>.{md,json}.

    .venv/bin/python bench/trace_route.py --checkpoint DIR --scenario roundabout-exit-2 \\
        [--scenario roundabout-exit-3] [--seeds 103000 103001] [--out trace_roundabout]

Per route, the ticks around the first where the model's plan and the expert's part (waypoint
4, 2 s ahead, more than --split-m apart sideways: a branch taken, not a yield the model skips): the car's speed, the speed each plan asks of the
controller (2 · ‖wp0 − wp1‖, LMDrive's), and how far apart the plans are at waypoints 2 and 4
(signed lateral: + the model's plan lies to the right of the expert's). It separates "the
model planned the wrong branch at the right speed" from "it planned the right branch too fast
and the car ran wide" — two faults with different cures (data vs. speed / controller).
Per contact (every route): the speed the expert would have asked for from the same states in
the 3 s before, and where the other vehicle was — "did not yield" against "was run into".
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

from apps.evaluate import InProcessServer, junction_outcome  # noqa: E402


def _plan_speed(wp) -> float:
    wp = np.asarray(wp, dtype=np.float64)                      # (5, 2) model frame, 0.5 s apart
    return float(2.0 * np.linalg.norm(wp[0] - wp[1]))


def trace(client, scenario: str, seed: int, sensor_spec) -> dict:
    from sim.drive import VehicleSim, drive_model
    sim = VehicleSim(scenario, seed, sensor_spec)
    ticks = []

    def on_tick(sim, r):
        sim.expert_action()               # the expert's plan from where the model put the car
        ex = sim.last_expert
        near = _nearest_vehicle(sim)
        mw = np.asarray(r.waypoints, dtype=np.float64)         # (5, 2) x right, y forward
        ew = np.asarray(ex.waypoints, dtype=np.float64)
        ticks.append({"step": sim.step_index, "s": round(float(sim.scorer.progress), 2),
                      "speed": round(float(sim.ego.speed), 2),
                      "model_v": round(_plan_speed(mw), 2),
                      "expert_v": round(_plan_speed(ew), 2),
                      "expert_target_v": round(float(ex.target_speed), 2),
                      "dlat2": round(float(mw[1, 0] - ew[1, 0]), 2),
                      "dlat4": round(float(mw[3, 0] - ew[3, 0]), 2),
                      "d4": round(float(np.linalg.norm(mw[3] - ew[3])), 2),
                      "steer": round(float(r.steer), 3), "end_fired": bool(r.end_fired),
                      "near": near})

    drive_model(client, sim, on_tick=on_tick)
    res = sim.result()
    collisions = [i.to_dict() for i in sim.scorer.infractions if i.kind.startswith("collision")]
    return {"scenario": scenario, "seed": seed, "ds": res.ds, "reason": res.reason,
            "junction": junction_outcome(sim), "instruction": sim.instruction, "ticks": ticks,
            "collisions": collisions}


def _nearest_vehicle(sim) -> dict | None:
    """The other vehicle nearest the ego: where it is in the model frame (x right, ahead =
    −y, m) and its speed — read at the tick before a contact, it says who ran into whom."""
    from sim.expert import to_model_frame
    ego = sim.ego
    others = [v for v in sim.env.road.vehicles if v is not ego]
    if not others:
        return None
    d = [float(np.linalg.norm(np.asarray(v.position) - np.asarray(ego.position))) for v in others]
    v = others[int(np.argmin(d))]
    x, y = to_model_frame(np.asarray(v.position)[None], ego.position, float(ego.heading))[0]
    return {"x": round(float(x), 2), "ahead": round(float(-y), 2), "v": round(float(v.speed), 2),
            "rel_heading": round(float((v.heading - ego.heading + np.pi) % (2 * np.pi) - np.pi), 2)}


def collision_rows(t: dict) -> list[dict]:
    """Per contact on route ``t``: the tick before it, and whether the expert, asked from the
    model's own states over the 3 s before, would have yielded: its target speed fell more
    than 2 m/s below the slowest the model's plan asked for in that time."""
    by_step = {k["step"]: i for i, k in enumerate(t["ticks"])}
    out = []
    for c in t.get("collisions", ()):
        i = by_step.get(c["step"] - 1, by_step.get(c["step"]))
        if i is None:
            continue
        k = t["ticks"][i]
        before = t["ticks"][max(0, i - 30):i + 1]
        ex_min = min(b["expert_target_v"] for b in before)
        model_min = min(b["model_v"] for b in before)
        n = k.get("near") or {}
        side = ("ahead" if n.get("ahead", 0) > 2.0 else "behind" if n.get("ahead", 0) < -2.0
                else "beside") if n else "?"
        out.append({"route": f"{t['scenario']} {t['seed']}", "step": c["step"], "kind": c["kind"],
                    "s": k["s"], "speed": k["speed"], "model_v": k["model_v"],
                    "expert_target_v": k["expert_target_v"], "expert_min_v_3s": ex_min,
                    "model_min_v_3s": model_min, "partner": side, "partner_x": n.get("x"),
                    "partner_ahead": n.get("ahead"), "partner_v": n.get("v"),
                    "partner_rel_heading": n.get("rel_heading"),
                    "expert_would_yield": ex_min < model_min - 2.0})
    return out


def split_at(t: dict, split_m: float) -> int | None:
    for i, k in enumerate(t["ticks"]):
        if abs(k["dlat4"]) > split_m:
            return i
    return None


def _command_line() -> str:
    """This run's arguments less the report's own (--report-only, --notes FILE)."""
    out, skip = [], False
    for a in sys.argv[1:]:
        if skip:
            skip = False
        elif a == "--notes":
            skip = True
        elif a != "--report-only" and not a.startswith("--notes="):
            out.append(a)
    return " ".join(out)


def report(routes: list[dict], args) -> str:
    lines = ["# Where the closed loop leaves the expert's plan\n",
             f"Produced by `python bench/trace_route.py {_command_line()}`: checkpoint "
             f"`{args.checkpoint}`. Per tick the model's answer and the expert's plan from the "
             f"same state; `v` columns are the speed each plan asks for (m/s), `Δlat` the "
             f"model's waypoint minus the expert's, sideways (m, + right).\n",
             "| route | outcome | DS | first tick plans part sideways (|Δlat wp4| > "
             f"{args.split_m} m) | route s (m) | speed | model v | expert v | Δlat wp2 | "
             "Δlat wp4 | mean speed − expert v over the 3 s before |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for t in routes:
        j = t["junction"] or {}
        out = f"{j.get('kind', '')} {j.get('taken', '')} / {j.get('instructed', '')}"
        i = split_at(t, args.split_m)
        if i is None:
            lines.append(f"| {t['scenario']} {t['seed']} | {out} | {t['ds']:.1f} | never | | | "
                         "| | | | |")
            continue
        k = t["ticks"][i]
        before = t["ticks"][max(0, i - 30):i] or [k]
        gap = np.mean([b["speed"] - b["expert_v"] for b in before])
        lines.append(f"| {t['scenario']} {t['seed']} | {out} | {t['ds']:.1f} | {k['step']} | "
                     f"{k['s']:.1f} | {k['speed']:.2f} | {k['model_v']:.2f} | "
                     f"{k['expert_v']:.2f} | {k['dlat2']:+.2f} | {k['dlat4']:+.2f} | "
                     f"{gap:+.2f} |")
    for t in routes:
        i = split_at(t, args.split_m)
        if i is None or args.focus == "collisions":
            continue
        lines += [f"\n## {t['scenario']} seed {t['seed']}: the 4 s before and 2 s after\n",
                  "| step | s (m) | speed | model v | expert v | Δlat wp2 | Δlat wp4 | steer |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for k in t["ticks"][max(0, i - 40):i + 21:5]:
            lines.append(f"| {k['step']} | {k['s']:.1f} | {k['speed']:.2f} | {k['model_v']:.2f} "
                         f"| {k['expert_v']:.2f} | {k['dlat2']:+.2f} | {k['dlat4']:+.2f} | "
                         f"{k['steer']:+.3f} |")
    rows = [r for t in routes for r in collision_rows(t)]
    if any("collisions" in t for t in routes):
        stop = sum(r["expert_would_yield"] for r in rows)
        lines += [f"\n## Collisions: {len(rows)} contacts on {len(routes)} routes\n",
                  f"At the tick before each contact, and over the 3 s before it, the speed the "
                  f"expert's plan asked for from the model's own states. \"Expert would yield\": "
                  f"in those 3 s its target speed fell more than 2 m/s below the slowest the "
                  f"model's plan asked for — the model did not yield where the expert would have "
                  f"({stop} of {len(rows)}). The partner is the nearest other vehicle at that "
                  f"tick (model frame: x right, ahead in metres; heading relative to the ego).\n",
                  "| route | step | kind | s (m) | speed | model v | expert target v | expert min "
                  "v (3 s) | model min v (3 s) | partner | x, ahead (m) | partner v | rel. heading "
                  "(rad) | expert would yield |",
                  "|---|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---|"]
        for r in rows:
            lines.append(f"| {r['route']} | {r['step']} | {r['kind']} | {r['s']:.1f} | "
                         f"{r['speed']:.2f} | {r['model_v']:.2f} | {r['expert_target_v']:.2f} | "
                         f"{r['expert_min_v_3s']:.2f} | {r['model_min_v_3s']:.2f} | "
                         f"{r['partner']} | {r['partner_x']}, {r['partner_ahead']} | "
                         f"{r['partner_v']} | {r['partner_rel_heading']} | "
                         f"{'yes' if r['expert_would_yield'] else 'no'} |")
    if getattr(args, "notes", None) and os.path.isfile(args.notes):
        with open(args.notes) as f:
            lines += ["", f.read()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--scenario", action="append", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[103000, 103001, 103002],
                   help="route seeds (the eval suite's seed S uses 100000 + 1000·S + k)")
    p.add_argument("--split-m", type=float, default=2.0)
    p.add_argument("--focus", choices=("split", "collisions"), default="split",
                   help="collisions: leave out the per-route tables around the sideways split")
    p.add_argument("--notes", default=None, help="a markdown file appended to the report")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="trace_route")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the report from --out's JSON; drive nothing")
    args = p.parse_args(argv)
    out = os.path.join(ROOT, "bench", "results", args.out)
    if args.report_only:
        with open(out + ".json") as f:
            routes = json.load(f)
        with open(out + ".md", "w") as f:
            f.write(report(routes, args))
        return 0
    from sim.client import Client
    routes = []
    with InProcessServer(args.checkpoint, "grpc", threads=args.threads) as srv:
        client = Client(srv.url, transport="grpc")
        spec = client.model_info().sensor_spec
        for sc in args.scenario:
            for s in args.seeds:
                t = trace(client, sc, s, spec)
                j = t["junction"] or {}
                print(f"[trace] {sc} {s}: DS {t['ds']:.1f} {t['reason']} "
                      f"{j.get('taken')} / {j.get('instructed')}", flush=True)
                routes.append(t)
    with open(out + ".json", "w") as f:
        json.dump(routes, f)
    with open(out + ".md", "w") as f:
        f.write(report(routes, args))
    print(f"wrote {out}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
