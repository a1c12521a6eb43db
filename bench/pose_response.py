"""Does the model see where it stands in its lane? → bench/results/pose_response.{md,json}.

For held-out scenes (the expert drives a route for a few seconds, then the ego is displaced
sideways or turned in place), each checkpoint is asked for its waypoints from a fresh session
(three frames of the displaced pose), and the expert plans from the same pose. A driver that
recovers moves its waypoints back towards the lane: the table gives, per checkpoint, the
least-squares gain of the model's lateral response against the expert's (1 = the expert's
recovery, 0 = the pose is ignored), for lateral offsets and for heading errors separately, and
the mean distance between the model's and the expert's waypoint 2 (1 s ahead).

    .venv/bin/python bench/pose_response.py --checkpoint checkpoints/vldrive-mini [DIR ...]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

HERE = os.path.dirname(os.path.abspath(__file__))
# (scenario, route seed, expert ticks before the displacement): held-out seeds (>= 100000)
SCENES = [("intersection-straight", 100003, 15), ("intersection-left", 100001, 12),
          ("highway-follow", 100002, 20), ("racetrack-follow", 100000, 30)]
OFFSETS_M = (-1.5, -0.75, 0.75, 1.5)
HEADINGS_RAD = (-0.2, -0.1, 0.1, 0.2)
WP = 1          # waypoint index 1 = 1 s ahead (0.5 s apart)


def _poses():
    yield 0.0, 0.0
    for d in OFFSETS_M:
        yield d, 0.0
    for h in HEADINGS_RAD:
        yield 0.0, h


def measure(checkpoint: str) -> dict:
    from sim.client import Client
    from sim.drive import VehicleSim
    from apps.evaluate import InProcessServer

    rows = []
    with InProcessServer(checkpoint, "grpc", threads=2).start() as srv:
        c = Client(srv.url, transport="grpc")
        spec = c.model_info().sensor_spec
        for name, seed, ticks in SCENES:
            sim = VehicleSim(name, seed, spec, instructions="normal")
            for _ in range(ticks):
                st, th, br = sim.expert_action()
                sim.apply(st, th, br)
            p0, h0 = sim.ego.position.copy(), float(sim.ego.heading)
            right = np.array([-math.sin(h0), math.cos(h0)])
            for dl, dh in _poses():
                sim.ego.position = p0 + dl * right
                sim.ego.heading = h0 + dh
                sim._frame_cache = None             # the sensors of the displaced pose
                sim.expert_action()
                expert = np.asarray(sim.last_expert.waypoints, dtype=np.float64)
                sid = c.create_session(sim.instruction).session_id
                try:
                    for k in range(3):
                        r = c.step(sid, k, sim.frame())
                finally:
                    c.close_session(sid)
                model = np.asarray(r.waypoints, dtype=np.float64)
                rows.append({"scene": name, "lateral_m": dl, "heading_rad": dh,
                             "model_x": float(model[WP, 0]), "expert_x": float(expert[WP, 0]),
                             "error_m": float(np.linalg.norm(model[WP] - expert[WP]))})
            sim.env.close()
        c.close()
    out = {"checkpoint": checkpoint, "rows": rows}
    for kind, key in (("lateral", "lateral_m"), ("heading", "heading_rad")):
        # response relative to the undisplaced pose of the same scene
        dm, de = [], []
        for name, _, _ in SCENES:
            base = next(r for r in rows if r["scene"] == name and r["lateral_m"] == 0.0
                        and r["heading_rad"] == 0.0)
            for r in rows:
                if r["scene"] == name and r[key] != 0.0:
                    dm.append(r["model_x"] - base["model_x"])
                    de.append(r["expert_x"] - base["expert_x"])
        dm, de = np.asarray(dm), np.asarray(de)
        out[f"{kind}_gain"] = float(dm @ de / max(float(de @ de), 1e-9))
    out["error_m"] = float(np.mean([r["error_m"] for r in rows]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", nargs="+", required=True)
    p.add_argument("--out", default=os.path.join(HERE, "results", "pose_response"))
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    res = [measure(ck) for ck in args.checkpoint]
    lines = ["| checkpoint | lateral gain | heading gain | waypoint-2 error vs expert (m) |",
             "|---|---:|---:|---:|"]
    for r in res:
        lines.append(f"| `{r['checkpoint']}` | {r['lateral_gain']:.2f} | "
                     f"{r['heading_gain']:.2f} | {r['error_m']:.2f} |")
    table = "\n".join(lines)
    print(table)
    md = [
        "# Pose response: does the model see where it stands in its lane?", "",
        f"Produced by `python bench/pose_response.py --checkpoint {' '.join(args.checkpoint)}` "
        f"on {platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')} "
        f"({time.perf_counter() - t0:.0f} s).", "",
        "Scenes (held-out seeds): " + ", ".join(f"{n} seed {s}" for n, s, _ in SCENES) +
        f". Displacements: lateral {list(OFFSETS_M)} m, heading {list(HEADINGS_RAD)} rad. "
        "Gain = least-squares slope of the model's lateral response of waypoint 2 (1 s ahead) "
        "against the expert's from the same pose: 1 recovers like the expert, 0 ignores the "
        "pose.", "", table, ""]
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(md))
    with open(args.out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
