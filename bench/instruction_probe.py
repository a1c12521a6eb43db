"""Does the model's driving depend on what the instruction says? An open-loop counterfactual.

For the junction routes of a dataset (intersection left / right / straight, roundabout exits
1–3), each route's recorded frames are stepped through the serving path (`VLDrive.step`, the
frame stride and window as served, features from the feature cache of the model's own
encoder) once per instruction of its family — the true one and the others ("turn left" on a
right-turn route, "second exit" on a first-exit route…) — and every frame's predicted
waypoints are compared with the expert's. A model that reads the instruction predicts the
expert's manoeuvre best under the true instruction; one that ignores it predicts the same
whatever it is told. Reported per scenario: the waypoint L1 under each instruction, the
share of manoeuvre frames whose best instruction (lowest L1) is the true one, and how far the
predictions move with the instruction (mean / max of the last waypoint's displacement).

    .venv/bin/python bench/instruction_probe.py --checkpoint .cache/model/out2 \\
        --data .cache/model/data [--routes 6] [--val-only] [--out bench/results/probe-NAME]

A second table is the roundabout's first branch, where exit 1 leaves the ring: on every
roundabout route, the frames from 15 m before to 3 m after the point where the same seed's
exit-1 route parts from the exit-2 route (``sim.scenarios``), with the last planned waypoint's
lateral position (model frame, right +; the ring curves left, exit 1 leaves to the right) of
the expert and of the model under each instruction. A model that reads "second exit" there
plans like the expert of an exit-2 route; one that does not, like exit 1's.

A third table (where the dataset has ``counterfactual.json``, ``vldrive collect --relabel``)
compares the model told a sibling's instruction with the expert's plan for that sibling from
the same state, on the last frames before the routes part.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

from apps.data.features import FeatureCache, encoder_hash  # noqa: E402
from apps.data.frames import FrameStore  # noqa: E402
from apps.train import TrainConfig, _is_val  # noqa: E402  (training's validation split)
from vldrive.checkpoint import load_checkpoint  # noqa: E402

# one plain wording per manoeuvre of a family (the simulator's generator has paraphrases;
# these are among them)
FAMILIES = {
    "intersection": {"intersection-left": "Turn left at the next intersection.",
                     "intersection-right": "Turn right at the next intersection.",
                     "intersection-straight": "Go straight at the next intersection."},
    "roundabout": {"roundabout-exit-1": "Take the first exit at the roundabout.",
                   "roundabout-exit-2": "Take the second exit at the roundabout.",
                   "roundabout-exit-3": "Take the third exit at the roundabout."},
}


def find_cache(data: str, model) -> FeatureCache:
    h = encoder_hash(model.encoder)
    root = os.path.join(data, ".vldrive")
    for d in sorted(os.listdir(root)):
        if d.startswith("features-") and d.endswith(h):
            return FeatureCache(os.path.join(root, d))
    raise SystemExit(f"no feature cache for encoder {h} under {root}: train an LM stage on "
                     f"this encoder first (it builds the cache)")


@torch.no_grad()
def drive(model, tok, feats: torch.Tensor, instruction: str, n: int) -> np.ndarray:
    """Step frames 0…n−1 under one instruction → predicted waypoints (n, K, 2)."""
    st = model.new_session()
    model.set_instruction(st, model.check_text(instruction, "instruction", tok))
    out = []
    for t in range(n):
        r = model.step([st], feats[t:t + 1], clear_on_end=False)[0]
        out.append(r.waypoints.float().numpy())
    return np.stack(out)


def first_branch_s(route_name: str) -> float | None:
    """s (m) along the route where the same seed's exit-1 and exit-2 routes part (> 0.5 m
    apart): the first branch of the ring. None for a route that is not a roundabout's."""
    return branch_s(route_name, 1)


def branch_s(route_name: str, k: int) -> float | None:
    """s (m) along the route where the same seed's exit-k and exit-(k+1) routes part (> 0.5 m
    apart): the ring's k-th branch. None for a route that is not a roundabout's."""
    from sim.scenarios import make_scenario
    scen, _, seed = route_name.partition("/seed")
    if not scen.startswith("roundabout-exit-") or not seed.isdigit():
        return None
    a = make_scenario(f"roundabout-exit-{k}", int(seed)).route
    b = make_scenario(f"roundabout-exit-{k + 1}", int(seed)).route
    s = np.arange(0.0, min(a.length, b.length), 0.25)
    apart = np.linalg.norm(a.points_at(s) - b.points_at(s), axis=-1) > 0.5
    return float(s[int(np.argmax(apart))]) if apart.any() else None


DECISION_FRAMES = 20     # the counterfactual table's frames: the last ones before the branch
RING_BINS = np.arange(40.0, 152.5, 7.5)     # s (m) bins of the along-the-ring table


def ring_profile(rs: np.ndarray, valid: np.ndarray, target: np.ndarray, preds: dict) -> dict:
    """The last planned waypoint's lateral position (m, right +) in bins of route position s
    (RING_BINS): the expert's and the model's under each instruction, {bin's lower s:
    {"frames", "expert", instruction: mean}}. Where the plan leaves the ring (right) or stays on
    it (left) shows which exit the model takes, branch by branch."""
    b = np.digitize(rs, RING_BINS) - 1
    out = {}
    for k in range(len(RING_BINS) - 1):
        at = valid & (b == k)
        if at.any():
            out[f"{RING_BINS[k]:g}"] = {"frames": int(at.sum()),
                                        "expert": float(target[at, -1, 0].mean()),
                                        **{s: float(pr[at, -1, 0].mean())
                                           for s, pr in preds.items()}}
    return out


def counterfactual_l1(preds: dict, target: np.ndarray, valid: np.ndarray, alts: list[dict],
                      true_s: str, last: int = DECISION_FRAMES) -> dict:
    """Against the counterfactual labels (apps.data.counterfactual: the expert's plan for a
    sibling route from the same state), on the last ``last`` labelled frames (the decision,
    just before the routes part): for each sibling s, the waypoint L1 of the model told s
    against that plan (``model``), of the route's own expert plan against it (``own_expert``:
    what a model that ignores the instruction scores), and of the model told the route's own
    instruction against its own expert (``model_own``). {sibling: {...}}, siblings the probe
    has no wording for left out."""
    out = {}
    for a in alts:
        s = a["scenario"]
        if s not in preds:
            continue
        w = np.asarray(a["waypoints"], dtype=np.float32)
        m = min(len(w), len(target))
        d = np.arange(max(0, m - last), m)
        d = d[valid[d]]
        if not len(d):
            continue
        out[s] = {"frames": int(len(d)),
                  "model": float(np.abs(preds[s][d] - w[d]).mean()),
                  "own_expert": float(np.abs(target[d] - w[d]).mean()),
                  "model_own": float(np.abs(preds[true_s][d] - target[d]).mean())}
    return out


def route_s(data: str, route_name: str, n: int) -> np.ndarray:
    """(n,) each recorded frame's progress along its route (m), from measurements_all.json."""
    with open(os.path.join(data, route_name, "measurements_all.json")) as f:
        ms = json.load(f)
    return np.array([float(m["s"]) for m in ms[:n]])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--routes", type=int, default=6, help="routes per scenario")
    p.add_argument("--val-only", action="store_true", help="validation routes only")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write OUT.md / OUT.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, tok = load_checkpoint(args.checkpoint)
    model.eval()
    store = FrameStore(os.path.join(args.data, ".vldrive", next(
        d for d in sorted(os.listdir(os.path.join(args.data, ".vldrive")))
        if d.startswith("frames-"))))
    cache = find_cache(args.data, model)
    res = {}
    t0 = time.perf_counter()
    for fam, scen in FAMILIES.items():
        for true_s in scen:
            names = [r.name for r in store.routes if r.name.startswith(true_s + "/")
                     and (not args.val_only or _is_val(r.name, TrainConfig.val_fraction))][:args.routes]
            rows = []
            for name in names:
                i = store.route_no[name]
                r = store.routes[i]
                # the first navigation instruction's frames (the manoeuvre)
                ids = np.asarray(r.instruction_id)
                n = int(np.argmax(ids != ids[0])) if (ids != ids[0]).any() else r.n
                feats = cache.clip(i, np.arange(n))                     # (n, N, C)
                target = np.asarray(r.waypoints[:n])                    # (n, K, 2)
                valid = np.asarray(r.waypoint_valid[:n]).all(1)
                preds = {s: drive(model, tok, feats, text, n) for s, text in scen.items()}
                l1 = {s: np.abs(pr - target).mean(axis=(1, 2)) for s, pr in preds.items()}
                # manoeuvre frames: where the family's manoeuvres disagree with each other in
                # the expert's future (the true target is far from straight ahead laterally)
                lat = np.abs(target[:, -1, 0])
                man = valid & (lat > 1.0)
                best = np.argmin(np.stack([l1[s] for s in scen]), axis=0)
                true_k = list(scen).index(true_s)
                disp = [np.linalg.norm(preds[s][:, -1] - preds[true_s][:, -1], axis=-1)
                        for s in scen if s != true_s]
                branch, branch2 = {}, {}
                if fam == "roundabout":
                    rs = route_s(args.data, name, n)
                    # the first branch on every route; the second (exit 2 leaves) on the routes
                    # still on the ring there: does the model count the exits it passed?
                    for k, into in ((1, branch), (2, branch2)):
                        if k == 2 and true_s == "roundabout-exit-1":
                            continue
                        sb = branch_s(name, k)
                        at = valid & (rs >= sb - 15.0) & (rs <= sb + 3.0) if sb is not None \
                            else np.zeros(n, bool)
                        if at.any():
                            into.update({"s_branch": sb, "frames": int(at.sum()),
                                         "expert_lat": float(target[at, -1, 0].mean()),
                                         "model_lat": {s: float(pr[at, -1, 0].mean())
                                                       for s, pr in preds.items()}})
                profile = {}
                if fam == "roundabout" and true_s != "roundabout-exit-1":
                    profile = ring_profile(rs, valid, target, preds)
                cf_path = os.path.join(args.data, name, "counterfactual.json")
                cf = {}
                if os.path.isfile(cf_path):
                    with open(cf_path) as f:
                        cf = counterfactual_l1(preds, target, valid,
                                               json.load(f)["alternatives"], true_s)
                rows.append({"route": name, "frames": n, "manoeuvre_frames": int(man.sum()),
                             "branch": branch, "branch2": branch2, "counterfactual": cf,
                             "ring_profile": profile,
                             "l1": {s: float(v[valid].mean()) for s, v in l1.items()},
                             "l1_manoeuvre": {s: float(v[man].mean()) if man.any() else None
                                              for s, v in l1.items()},
                             "true_best_share": float((best[man] == true_k).mean())
                             if man.any() else None,
                             "disp_mean": float(np.mean([d.mean() for d in disp])),
                             "disp_max": float(np.max([d.max() for d in disp]))})
                print(f"[probe] {name}: n={n} man={int(man.sum())} "
                      f"L1 " + " ".join(f"{s.split('-', 1)[1]}={rows[-1]['l1'][s]:.2f}"
                                        for s in scen)
                      + f" true-best {rows[-1]['true_best_share']} disp "
                        f"{rows[-1]['disp_mean']:.2f}/{rows[-1]['disp_max']:.2f} m", flush=True)
            res[true_s] = rows
    wall = time.perf_counter() - t0

    lines = [f"# Instruction probe: `{args.checkpoint}`\n",
             f"`python bench/instruction_probe.py {' '.join(sys.argv[1:])}` ({wall:.0f} s). "
             "Open loop over recorded expert frames, served stride and window. L1: mean "
             "waypoint L1 (m) against the expert under each instruction of the family (the "
             "route's own one in bold), over the frames where the expert's last waypoint is "
             "more than 1 m off straight ahead (the manoeuvre); true best: share of those frames "
             "where the true instruction's prediction is the closest; displacement: how far "
             "the last predicted waypoint moves when the instruction is swapped.\n",
             "| scenario | routes | " + "L1 under each instruction (manoeuvre frames) | "
             "true best | displacement mean / max (m) |", "|---|---:|---|---:|---:|"]
    for true_s, rows in res.items():
        if not rows:
            continue
        scen = next(sc for sc in FAMILIES.values() if true_s in sc)
        cells = []
        for s in scen:
            vals = [r["l1_manoeuvre"][s] for r in rows if r["l1_manoeuvre"][s] is not None]
            v = f"{np.mean(vals):.2f}" if vals else "–"
            cells.append(f"{'**' if s == true_s else ''}{s.split('-', 1)[1]} {v}"
                         f"{'**' if s == true_s else ''}")
        tb = [r["true_best_share"] for r in rows if r["true_best_share"] is not None]
        lines.append(f"| {true_s} | {len(rows)} | {' · '.join(cells)} | "
                     f"{np.mean(tb):.2f} | {np.mean([r['disp_mean'] for r in rows]):.2f} / "
                     f"{np.max([r['disp_max'] for r in rows]):.2f} |")
    for key, title in (("branch", "The roundabout's first branch (exit 1 leaves the ring)"),
                       ("branch2", "The roundabout's second branch (exit 2 leaves the ring)")):
        br = {t: [r[key] for r in rows if r.get(key)] for t, rows in res.items()
              if t.startswith("roundabout")}
        if not any(br.values()):
            continue
        scen = FAMILIES["roundabout"]
        lines += [f"\n## {title}\n",
                  "Frames from 15 m before to 3 m after the branch; the last planned waypoint's "
                  "lateral position (m, right +), mean over the frames and routes.\n",
                  "| route's exit | routes (frames) | expert | " +
                  " | ".join(f"model told {s.split('-', 1)[1]}" for s in scen) + " |",
                  "|---|---:|---:|" + "---:|" * len(scen)]
        for t, bs in br.items():
            if not bs:
                continue
            cells = [f"{np.mean([b['model_lat'][s] for b in bs]):+.2f}" for s in scen]
            cells = [f"**{c}**" if s == t else c for c, s in zip(cells, scen)]
            lines.append(f"| {t} | {len(bs)} ({sum(b['frames'] for b in bs)}) | "
                         f"{np.mean([b['expert_lat'] for b in bs]):+.2f} | " +
                         " | ".join(cells) + " |")
    for t in ("roundabout-exit-2", "roundabout-exit-3"):
        profs = [r["ring_profile"] for r in res.get(t, []) if r.get("ring_profile")]
        keys = [f"{x:g}" for x in RING_BINS[:-1] if any(f"{x:g}" in p for p in profs)]
        if not keys:
            continue
        scen = FAMILIES["roundabout"]
        b1, b2 = (np.mean([r[k]["s_branch"] for r in res[t] if r.get(k)] or [np.nan])
                  for k in ("branch", "branch2"))
        lines += [f"\n## Along the ring: {t} routes\n",
                  f"The last planned waypoint's lateral position (m, right +: leaving the ring; "
                  f"left −: staying on it) by route position s (bins of "
                  f"{RING_BINS[1] - RING_BINS[0]:g} m, frame-weighted mean over the routes); "
                  f"the first branch is at s ≈ {b1:.1f} m, the second at s ≈ {b2:.1f} m.\n",
                  "| | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]

        def cell(k, who):
            fr = [(p[k]["frames"], p[k][who]) for p in profs if k in p]
            n = sum(f for f, _ in fr)
            return f"{sum(f * v for f, v in fr) / n:+.1f}"
        lines.append("| expert | " + " | ".join(cell(k, "expert") for k in keys) + " |")
        for s in scen:
            label = f"told {s.split('-', 1)[1]}"
            label = f"**{label}**" if s == t else label
            lines.append(f"| {label} | " + " | ".join(cell(k, s) for k in keys) + " |")
    pairs = [(t, s) for t, rows in res.items() for s in FAMILIES[
        "roundabout" if t.startswith("roundabout") else "intersection"]
        if any(s in r.get("counterfactual", {}) for r in rows)]
    if pairs:
        lines += ["\n## Told another way, against the expert's plan for it (counterfactual "
                  "labels)\n",
                  f"The last {DECISION_FRAMES} frames before the route parts from the sibling "
                  "it is told to take (`counterfactual.json`, the expert's plan for that route "
                  "from the same state): waypoint L1 (m) of the model told the sibling against "
                  "that plan, of the route's own expert plan against it (a model that ignores "
                  "the instruction scores about this), and of the model told the route's own "
                  "instruction against its own expert. Ratio: model / own expert (below 1: the "
                  "instruction moves the plan the right way).\n",
                  "| route | told | routes (frames) | model vs that plan | own expert vs that "
                  "plan | ratio | model told its own |", "|---|---|---:|---:|---:|---:|---:|"]
        for t, s in pairs:
            cs = [r["counterfactual"][s] for r in res[t] if s in r.get("counterfactual", {})]
            fr = sum(c["frames"] for c in cs)
            wm = lambda k: sum(c[k] * c["frames"] for c in cs) / fr   # noqa: E731
            lines.append(f"| {t} | {s.split('-', 1)[1]} | {len(cs)} ({fr}) | "
                         f"{wm('model'):.2f} | {wm('own_expert'):.2f} | "
                         f"{wm('model') / max(wm('own_expert'), 1e-9):.2f} | "
                         f"{wm('model_own'):.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out + ".md", "w") as f:
            f.write(text)
        with open(args.out + ".json", "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
