"""Counterfactual instruction labels: at a junction, the expert's plan for every OTHER way the
navigator could have sent the car, from the very same state.

Why: the model's first-branch decision is underfit (``bench/instruction_probe.py``'s branch
table: told "second exit", models trained on the plain data still plan halfway between
leaving at exit 1 and staying on the ring, on routes they were trained on). In the plain data an
instruction and the scene ahead always come together, so the camera alone nearly predicts the
plan; pairing one input with several instructions and their plans leaves the instruction as
the only thing that tells them apart.

How: while a junction route is collected (``sim.scenarios.siblings``: a junction's other
turns, a roundabout's other exits, built on the route's own environment), one more
:class:`sim.expert.Expert` per sibling route is stepped beside the one that drives, on every
tick from the route's start for as long as the ego has not passed the point where the two
routes part (``Sibling.s_branch``; the routes are the same before it, so is the ego's route
position on them). Its planned waypoints from that state are the sibling instruction's labels.
Nothing the car does depends on them.

File ``<route>/counterfactual.json`` (a side file: the frame store, the feature cache and the
instruction lists do not read it, so their keys and contents stay the same)::

    {"route_path": ..., "scenario": ..., "alternatives": [
        {"scenario": "roundabout-exit-2", "instruction": <text, said when the route's first
         instruction was>, "instruction_id": 23, "instruction_args": [], "s_branch": 65.0,
         "waypoints": [<frame 0's 5 x [x, y], model frame>, <frame 1's>, ...]}, ...]}

``waypoints`` covers frames 0 … len − 1, the frames before the branch; they all lie in the
route's first navigation entry (the junction instruction: the next one comes after the exit).
Routes collected before this existed get their labels from ``vldrive collect --out DIR
--relabel``, which replays every route without rendering (the same code path as collection,
checked against the recorded measurements frame by frame) and writes only these files.

Training (``vldrive train --counterfactual P``, ``ClipSampler``): a sampled clip of such an
entry that ends before an alternative's last labelled frame is, with probability P, given that
alternative's instruction text, instruction id and waypoint targets instead.
"""
from __future__ import annotations

import json
import os

import numpy as np

__all__ = ["FILE", "Alternatives", "divergence", "read_counterfactual", "relabel"]

FILE = "counterfactual.json"


class Alternatives:
    """The sibling routes' experts of one collected route (collect_route steps it)."""

    def __init__(self, sim):
        from sim.expert import Expert
        from sim.scenarios import siblings
        self.sibs = siblings(sim.sc)
        self.experts = [Expert(sb.route, sim.sc.cruise_speed, zones=sb.zones)
                        for sb in self.sibs]
        # said when the route's own first instruction is: at construction (step 0)
        s0 = float(sim.scorer.progress)
        self.texts = [sb.event.text(s0) for sb in self.sibs]
        self.waypoints: list[list] = [[] for _ in self.sibs]
        self.open = [True] * len(self.sibs)

    def __bool__(self) -> bool:
        return bool(self.sibs)

    def observe(self, sim, s: float) -> None:
        """One tick, before the control is applied: ``s`` is the ego's position on the route
        (the driving expert's projection; the same on a sibling before its branch)."""
        if not any(self.open):
            return
        others = sim.others()
        for i, (sb, ex) in enumerate(zip(self.sibs, self.experts)):
            if not self.open[i] or s > sb.s_branch:
                self.open[i] = False        # passed the branch: that way is gone for good
                continue
            a = ex.act(sim.ego, others)
            self.waypoints[i].append([[round(float(x), 4) + 0.0, round(float(y), 4) + 0.0]
                                      for x, y in a.waypoints])

    def record(self, rel: str, scenario: str, match_args) -> dict:
        alts = []
        for sb, text, wps in zip(self.sibs, self.texts, self.waypoints):
            iid = sb.event.instruction_id()
            alts.append({"scenario": sb.name, "instruction": text, "instruction_id": iid,
                         "instruction_args": match_args(iid, text) or [],
                         "s_branch": round(sb.s_branch, 3), "waypoints": wps})
        return {"route_path": rel, "scenario": scenario, "alternatives": alts}


def read_counterfactual(root: str, routes: dict[str, int]) -> dict[int, list[dict]]:
    """``{route_no: [alternative, ...]}`` for the routes of ``routes`` ({route path: route_no},
    the frame store's) that have a counterfactual file; each alternative's ``waypoints`` as a
    float32 (n, K, 2) array. A file that does not belong to its route is an error."""
    out: dict[int, list[dict]] = {}
    for rel, no in routes.items():
        p = os.path.join(root, rel, FILE)
        if not os.path.isfile(p):
            continue
        with open(p, encoding="utf-8") as f:
            d = json.load(f)
        if d.get("route_path") != rel:
            raise ValueError(f"{p}: route_path {d.get('route_path')!r} is not {rel!r}")
        alts = []
        for a in d.get("alternatives", []):
            w = np.asarray(a["waypoints"], dtype=np.float32)
            if w.size == 0:
                continue
            if w.ndim != 3 or w.shape[2] != 2 or not np.isfinite(w).all():
                raise ValueError(f"{p}: {a.get('scenario')}: waypoints must be n x K x 2 "
                                 f"finite numbers, got shape {w.shape}")
            alts.append(dict(a, waypoints=w))
        if alts:
            out[no] = alts
    return out


def divergence(cf: dict[int, list[dict]], store) -> dict[int, np.ndarray]:
    """``{route_no: (n,) float32}``: at each frame of a labelled route, how far apart the plans
    for its instructions lie — the largest mean |Δ| (m, over the K waypoints and x / y, the
    waypoint loss's own L1) between any two of the route's own plan and the alternatives'
    that label that frame; 0 where only one plan is known. It is ~0 far from the junction
    (every instruction drives the same road) and peaks where the routes part, so it marks the
    frames whose targets only the instruction can tell apart (``vldrive train
    --decision-weight``)."""
    out: dict[int, np.ndarray] = {}
    for no, alts in cf.items():
        r = store.routes[no]
        n = min(max(len(a["waypoints"]) for a in alts), r.n)
        own = np.asarray(r.waypoints[:n], np.float32)                    # (n, K, 2)
        own_ok = np.asarray(r.waypoint_valid[:n]).all(axis=1)            # (n,)
        plans = [(own, own_ok)]
        for a in alts:
            w = np.zeros_like(own)
            m = min(len(a["waypoints"]), n)
            w[:m] = a["waypoints"][:m]
            ok = np.zeros(n, bool)
            ok[:m] = True
            plans.append((w, ok))
        d = np.zeros(n, np.float32)
        for i in range(len(plans)):
            for j in range(i + 1, len(plans)):
                (wi, oi), (wj, oj) = plans[i], plans[j]
                dij = np.abs(wi - wj).mean(axis=(1, 2))                  # (n,)
                d = np.maximum(d, np.where(oi & oj, dij, 0.0))
        full = np.zeros(r.n, np.float32)
        full[:n] = d
        out[no] = full
    return out


def relabel(root: str, workers: int = 1, progress: bool = True) -> dict:
    """Write the counterfactual file of every junction route collected under ``root`` (by
    ``vldrive collect``, not DAgger) by replaying it without rendering. → summary."""
    import time

    from sim.scenarios import GROUPS

    from . import collect as co
    t0 = time.perf_counter()
    tasks, skipped = [], []
    junctions = GROUPS["intersection"] + GROUPS["roundabout"]
    for rec in co._ours(root):
        if rec["scenario"] not in junctions:
            continue                               # no siblings: nothing to label
        st = rec.get("settings", {})
        if "policy" in st:
            skipped.append(rec["route_path"])      # a model drove: the replay needs it
            continue
        tasks.append(dict(root=root, scenario=rec["scenario"], seed=int(rec["seed"]),
                          noise=float(st.get("noise", 0.0)), notices=bool(st.get("notices", True)),
                          route_m=st.get("route_m"), max_steps=st.get("max_steps"),
                          labels_only=True))
    results = []
    bar = None
    if progress:
        import sys

        from tqdm import tqdm
        bar = tqdm(total=len(tasks), unit="route", file=sys.stderr, desc="relabel",
                   dynamic_ncols=True)

    def done(r: dict) -> None:
        results.append(r)
        if bar is not None:
            bar.update(1)

    try:
        co.run_tasks(tasks, workers, done)
    finally:
        if bar is not None:
            bar.close()
    return {"routes": len(results), "skipped_policy_routes": skipped,
            "labelled_routes": sum(1 for r in results if r["alternatives"]),
            "labelled_frames": sum(r["counterfactual_frames"] for r in results),
            "wall_s": round(time.perf_counter() - t0, 3)}
