"""`vldrive eval`: the closed-loop route suite (LangAuto-style splits) on held-out seeds.

    vldrive eval [--checkpoint DIR] [--split tiny|short|long|all] [--seed S] [--json]
                 [--url URL] [--transport grpc|rest] [--routes N] [--report-dir DIR]
                 [--no-floor] [--no-expert] [--no-model] [--misleading] [--threads T]

Splits by route length, like LangAuto's (every route's length is checked against its split
before anything is driven; a route outside its range is an error that names it):

  tiny   < 150 m     intersection-left, -straight, -right, roundabout-exit-1   4 routes each = 16
  short  150-500 m   highway-follow, highway-lane-left, highway-lane-right,
                     racetrack-follow, roundabout-exit-2, roundabout-exit-3    3 routes each = 18
  long   > 500 m     highway-follow and racetrack-follow extended to ~600 m    4 routes each = 8

Held-out seeds: the training data (`vldrive collect`) drives route seeds 0 ... 9999, so route k
of every scenario here uses seed 100000 + 1000*S + k (S = --seed, default 0; another S draws
another suite of the same shape; --routes N overrides the routes per scenario, N <= 1000).
A long route and the short route of the same scenario and seed start alike (the racetrack's
first ~220 m are the same road and traffic; the long highway has more traffic) but are scored
over their own lengths, with their own navigator scripts.

Drivers on the same routes: `expert` (the simulator's reference driver, no server: the
ceiling), `model` (the checkpoint with the navigator's instructions), `floor` (the same
model given an EMPTY instruction: what it does without language) and, with --misleading,
`misleading` (the model with LMDrive's misleading instructions injected: an impossible
instruction — turn where there is no junction, the wrong exit — held 2 s, then the true one
again; LMDrive's robustness column). Per split and driver: DS,
RC, IS (means over routes, as LMDrive averages them), routes, completed routes, collisions,
and the instruction-match rate at junctions, read off the driven trajectory: `turn_match`
(intersection routes: did the vehicle leave the junction left / straight / right as
instructed; `none` if it never cleared it) and `exit_match` (roundabout routes: which exit it
took). `model_ds_over_expert` is the model's DS over the expert's.

The model runs behind a server: --url (with --transport) uses a running one; otherwise the real
service stack (engine + gRPC, or REST via uvicorn for --transport rest) is started in this
process on a free loopback port from --checkpoint or the default checkpoint
(`vldrive.config.default_checkpoint()`) and torn down at the end.

Output: a table (rows expert / model / floor, columns DS RC IS and the match rates per split)
on stdout, or with --json only a JSON object {split: {"model": {...}, "floor": {...},
"expert": {...}, "model_ds_over_expert": x}, "meta": {...}}. --report-dir DIR writes a
bird's-eye PNG per route and report.json under DIR/<split>/<driver>/, and DIR/eval.json.
Progress goes to stderr.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

# Nothing heavy at module level: `vldrive` imports this module to build its parser, and
# `vldrive serve` must set OMP_WAIT_POLICY before torch is imported. numpy, highway-env, the
# simulator and torch are imported inside the functions that need them.

__all__ = ["SPLITS", "SEED_BASE", "SEED_STRIDE", "DEFAULT_THREADS", "Split", "route_seeds",
           "split_routes", "verify_split_lengths", "junction_outcome", "classify_turn",
           "classify_exit", "evaluate", "format_table", "InProcessServer", "add_arguments",
           "run"]

SEED_BASE = 100000      # training routes use seeds 0 ... 9999 (vldrive collect)
SEED_STRIDE = 1000      # --seed S: route k of each scenario has seed SEED_BASE + S·1000 + k

# torch intra-op threads for the in-process engine. The closed loop is synchronous (one
# vehicle: the simulator renders a frame, waits for the model's answer, then steps), so the
# simulator and the model never compute at the same time and a second engine thread could in
# principle use the core the waiting simulator leaves idle (OMP_WAIT_POLICY=PASSIVE is set
# before torch is imported, so idle OpenMP workers sleep instead of spinning against the
# simulator). Measured on the 2-core dev machine, vldrive-mini (random weights), one
# intersection-left route of 100 ticks, the simulator in the same process, runs 1/2/1/2/1/2
# interleaved while another process kept 1-2 cores busy (training, load average 3-4):
#   threads=1: 10.1, 10.5 s per route, 64 ms per server step (14.2 s in the first, cold run)
#   threads=2: 11.8, 11.6 s per route, 77 ms per server step (18.1 s in its first run)
# With less than a whole core free the second OpenMP thread only time-slices with the first
# (and with the gRPC and simulator threads) and loses; 1 is also what the server's own
# settings recommend when a simulator shares the machine. --threads overrides.
DEFAULT_THREADS = 1


@dataclass(frozen=True)
class Split:
    name: str
    scenarios: tuple[str, ...]
    routes: int                 # routes per scenario
    min_m: float                # route length range: min_m <= length < max_m (long: > min_m)
    max_m: float
    route_m: float | None = None   # passed to make_scenario (extends the extendable builders)

    def contains(self, length: float) -> bool:
        """tiny: length < max_m; long: length > min_m; in between: min_m <= length <= max_m."""
        if self.min_m <= 0:
            return length < self.max_m
        if math.isinf(self.max_m):
            return length > self.min_m
        return self.min_m <= length <= self.max_m

    def range_text(self) -> str:
        if self.min_m == 0:
            return f"< {self.max_m:g} m"
        if math.isinf(self.max_m):
            return f"> {self.min_m:g} m"
        return f"{self.min_m:g}-{self.max_m:g} m"


SPLITS: dict[str, Split] = {
    "tiny": Split("tiny", ("intersection-left", "intersection-straight", "intersection-right",
                           "roundabout-exit-1"), 4, 0.0, 150.0),
    "short": Split("short", ("highway-follow", "highway-lane-left", "highway-lane-right",
                             "racetrack-follow", "roundabout-exit-2", "roundabout-exit-3"),
                   3, 150.0, 500.0),
    "long": Split("long", ("highway-follow", "racetrack-follow"), 4, 500.0, math.inf,
                  route_m=600.0),
}
DRIVERS = ("expert", "model", "misleading", "floor")
DRIVER_LABELS = {"expert": "expert (ceiling)", "model": "model",
                 "misleading": "model, misleading instr.", "floor": "floor (no instruction)"}
# the instructions each driver is given (sim.drive.VehicleSim's modes)
DRIVER_INSTRUCTIONS = {"expert": "normal", "model": "normal", "misleading": "misleading",
                       "floor": "empty"}


def route_seeds(seed: int, routes: int) -> list[int]:
    """Route seeds of suite ``seed``: SEED_BASE + SEED_STRIDE·seed + k, k < routes."""
    if not 1 <= int(routes) <= SEED_STRIDE:
        raise ValueError(f"routes: must be between 1 and {SEED_STRIDE}, got {routes}")
    if int(seed) < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    base = SEED_BASE + SEED_STRIDE * int(seed)
    return [base + k for k in range(int(routes))]


def _splits(split: str) -> list[Split]:
    if split == "all":
        return list(SPLITS.values())
    if split not in SPLITS:
        raise ValueError(f"split: must be one of {', '.join(SPLITS)} or all, got {split!r}")
    return [SPLITS[split]]


def split_routes(sp: Split, seed: int = 0, routes: int | None = None,
                 scenarios=None) -> list[tuple[str, int]]:
    """(scenario, route seed) of a split, scenario-major (the order they are driven in)."""
    from sim.scenarios import expand
    names = expand(scenarios) if scenarios is not None else list(sp.scenarios)
    seeds = route_seeds(seed, sp.routes if routes is None else routes)
    return [(n, s) for n in names for s in seeds]


def verify_split_lengths(sp: Split, pairs: list[tuple[str, int]],
                         route_m: float | None = None) -> dict[str, list[float]]:
    """Build every route of the split and check its length lies in the split's range.
    → {scenario: [length per route]}; raises ValueError naming every route outside it (e.g. a
    scenario that cannot be made long enough for the long split)."""
    from sim.scenarios import EXTENDABLE, make_scenario
    rm = sp.route_m if route_m is None else route_m
    lengths: dict[str, list[float]] = {}
    bad = []
    for name, s in pairs:
        sc = make_scenario(name, s, route_m=rm)
        L = float(sc.route.length)
        sc.env.close()
        lengths.setdefault(name, []).append(round(L, 2))
        if not sp.contains(L):
            hint = ""
            if sp.name == "long" and name not in EXTENDABLE:
                hint = f" ({name} cannot be extended: only {', '.join(EXTENDABLE)} can)"
            bad.append(f"{name} seed {s}: {L:.1f} m{hint}")
    if bad:
        raise ValueError(f"split {sp.name}: routes outside {sp.range_text()}: " + "; ".join(bad))
    return lengths


# --- which way did it go ---------------------------------------------------------------------

def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _junction_geometry(sc):
    """→ (centre, r_in, r_out): the vehicle has entered the junction once within r_in of the
    centre, and has left it by the exit it is on when it is next beyond r_out."""
    import numpy as np
    net = sc.env.road.network
    if sc.group == "intersection":
        # intersection-v0: the incoming lanes o<k> → ir<k> end at the junction box (11 m from
        # its centre); an exit is cleared 3 m beyond the box
        ends = np.array([net.get_lane((f"o{k}", f"ir{k}", 0)).end for k in range(4)], float)
        c = ends.mean(axis=0)
        r = float(np.max(np.linalg.norm(ends - c, axis=1)))
        return c, r, r + 3.0
    if sc.group == "roundabout":
        # roundabout-v0: two ring lanes (radii 20 and 24 m) and sine exit lanes ending 43 m
        # out; inside = on the ring (outer lane + its width), out = halfway to the exit's end
        ring = net.graph["se"]["ex"]
        c = np.asarray(ring[0].center, dtype=float)
        r_in = float(max(ln.radius for ln in ring)) + 4.0
        ex = net.get_lane(("ex", "exs", 0))
        r_end = float(np.linalg.norm(np.asarray(ex.position(ex.length, 0.0)) - c))
        return c, r_in, 0.5 * (r_in + r_end)
    raise ValueError(f"scenario: {sc.name} has no junction")


def _exit_point(positions, c, r_in: float, r_out: float):
    """The first position beyond r_out after the first one within r_in (None if never)."""
    import numpy as np
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    d = np.linalg.norm(p - c, axis=1)
    inside = np.nonzero(d <= r_in)[0]
    if not len(inside):
        return None
    out = np.nonzero(d[inside[0]:] > r_out)[0]
    return None if not len(out) else p[inside[0] + out[0]]


def classify_turn(sc, positions) -> str:
    """Which way a trajectory (world positions, in order) left an intersection scenario's
    junction, relative to the approach: "left" / "straight" / "right", or "none" if it never
    cleared the junction (stopped before it, still inside at the end, or came back out on
    the approach side). The exit's bearing from the junction centre against the route's
    initial heading: within ±45° straight, +45°…+135° right (heading grows to the right),
    −135°…−45° left."""
    c, r_in, r_out = _junction_geometry(sc)
    q = _exit_point(positions, c, r_in, r_out)
    if q is None:
        return "none"
    rel = _wrap_deg(math.degrees(math.atan2(q[1] - c[1], q[0] - c[0])
                                 - sc.route.heading_at(0.0)))
    if abs(rel) <= 45.0:
        return "straight"
    if 45.0 < rel <= 135.0:
        return "right"
    if -135.0 <= rel < -45.0:
        return "left"
    return "none"


def classify_exit(sc, positions) -> int | None:
    """Which exit of a roundabout scenario a trajectory took: 1, 2, 3 counted from the entry
    in the driving direction (counter-clockwise on screen: east, north, west for the south
    entry), 4 = all the way round to the entry road; None if it never left the ring (or
    never entered it)."""
    c, r_in, r_out = _junction_geometry(sc)
    q = _exit_point(positions, c, r_in, r_out)
    if q is None:
        return None
    start = sc.route.points[0]
    ref = math.degrees(math.atan2(start[1] - c[1], start[0] - c[0]))
    ang = math.degrees(math.atan2(q[1] - c[1], q[0] - c[0]))
    k = int(((ref - ang) % 360.0 + 45.0) // 90.0) % 4
    return 4 if k == 0 else k


def _instructed(sc):
    if sc.group == "intersection":
        return sc.name.split("-", 1)[1]
    return int(sc.info["exit"])


def junction_outcome(sim, positions=None) -> dict | None:
    """For a driven VehicleSim on an intersection / roundabout route: {"kind": "turn" |
    "exit", "instructed", "taken", "match"}; None for other scenarios. ``positions`` defaults
    to the drive's trajectory (sim.history positions plus the final one)."""
    import numpy as np
    sc = sim.sc
    if sc.group not in ("intersection", "roundabout"):
        return None
    if positions is None:
        positions = [(h.x, h.y) for h in sim.history] + [tuple(np.asarray(sim.ego.position))]
    if sc.group == "intersection":
        taken = classify_turn(sc, positions)
        kind = "turn"
    else:
        taken = classify_exit(sc, positions)
        kind = "exit"
    want = _instructed(sc)
    return {"kind": kind, "instructed": want, "taken": taken if taken is not None else "none",
            "match": taken == want}


# --- the in-process server -------------------------------------------------------------------

def _set_omp_policy() -> None:
    # before torch is first imported (no effect afterwards): idle OpenMP workers sleep
    # instead of spinning against the simulator (see apps.cli.cmd_serve)
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


class InProcessServer:
    """The real service stack (engine + gRPC, or engine + REST via uvicorn) on a free loopback
    port in background threads: ``with InProcessServer(ckpt, "grpc", threads=2) as srv:``
    ``Client(srv.url, srv.transport)``."""

    def __init__(self, checkpoint: str, transport: str = "grpc", threads: int = DEFAULT_THREADS,
                 dtype: str = "fp32"):
        if transport not in ("grpc", "rest"):
            raise ValueError(f"transport: must be grpc or rest, got {transport!r}")
        self.checkpoint = str(checkpoint)
        self.transport = transport
        self.threads = int(threads)
        self.dtype = dtype
        self.url: str | None = None
        self.engine = None
        self._grpc = None
        self._uv = None
        self._uv_thread: threading.Thread | None = None

    def start(self) -> "InProcessServer":
        _set_omp_policy()
        import torch

        from service.server import build_engine
        from service.settings import ServerSettings

        # the main thread (the simulator, model loading) stays single-threaded; the engine's
        # worker sets self.threads for itself (as `vldrive serve` does)
        torch.set_num_threads(1)
        s = ServerSettings(checkpoint=self.checkpoint, dtype=self.dtype, host="127.0.0.1",
                           threads=self.threads, warmup=False, log_level="warning",
                           http_port=0, grpc_port=0).validate()
        self.engine = build_engine(s).start()
        try:
            if self.transport == "grpc":
                from service.grpc_server import build_server, set_serving
                self._grpc, port, hs = build_server(self.engine, "127.0.0.1:0")
                self._grpc.start()
                set_serving(hs, True)
                self.url = f"127.0.0.1:{port}"
            else:
                self._start_rest()
            self.engine.ready.wait(60.0)
        except BaseException:
            self.stop()
            raise
        return self

    def _start_rest(self) -> None:
        import socket

        import uvicorn

        from service.rest import create_app
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        config = uvicorn.Config(create_app(self.engine), log_level="warning", access_log=False,
                                timeout_graceful_shutdown=2)
        self._uv = uvicorn.Server(config)      # not the main thread: no signal handlers
        self._uv_thread = threading.Thread(target=self._uv.run, kwargs={"sockets": [sock]},
                                           name="vldrive-eval-rest", daemon=True)
        self._uv_thread.start()
        end = time.monotonic() + 30.0
        while not self._uv.started:
            if not self._uv_thread.is_alive() or time.monotonic() > end:
                raise RuntimeError("server: the in-process REST server did not start")
            time.sleep(0.02)
        self.url = f"http://127.0.0.1:{port}"

    def stop(self) -> None:
        if self._grpc is not None:
            self._grpc.stop(grace=1.0).wait(5.0)
            self._grpc = None
        if self._uv is not None:
            self._uv.should_exit = True
            if self._uv_thread is not None:
                self._uv_thread.join(10.0)
            self._uv = self._uv_thread = None
        if self.engine is not None:
            self.engine.stop()
            self.engine = None

    def __enter__(self) -> "InProcessServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _resolve_checkpoint(checkpoint) -> str:
    from vldrive.config import default_checkpoint
    if checkpoint is None:
        d = default_checkpoint()
        if d is None:
            raise FileNotFoundError("checkpoint: no default checkpoint found; run `make model` "
                                    "to train one, or pass --checkpoint DIR")
        return d
    if not os.path.isfile(os.path.join(str(checkpoint), "config.json")):
        raise FileNotFoundError(f"checkpoint: {checkpoint} is not a checkpoint directory (no "
                                f"config.json); run `make model` or pass --checkpoint DIR")
    return str(checkpoint)


# --- driving ---------------------------------------------------------------------------------

def _drive(client, pairs, driver: str, instructions: str, sensor_spec, max_steps, route_m,
           report_dir: Path | None, progress: bool, tag: str):
    """Drive every (scenario, seed) with one driver → sim.drive.DriveReport: the simulator's
    run loop (sim.drive.run_routes), with the junction outcome read off each driven
    trajectory by its per-route hook, and eval's driver name ("floor" is the model on
    empty instructions) and progress line."""
    from sim.drive import run_routes

    def on_route(sim, res) -> dict:
        extra = {"driver": driver,
                 # impossible instructions the navigator injected (misleading mode only)
                 "misleading_said": sum(1 for x in sim.spoken if x["kind"] == "misleading")}
        j = junction_outcome(sim)
        if j is not None:
            extra["junction"] = j
        if progress:
            jt = f" {j['kind']}={j['taken']}/{j['instructed']}" if j else ""
            print(f"[eval {tag}] {sim.scenario} seed={sim.seed} {res.length_m:.0f} m: "
                  f"RC={res.rc:.1f} IS={res.is_:.3f} DS={res.ds:.1f} {res.reason} "
                  f"steps={res.steps}{jt} ({res.extra['wall_s']:.1f} s)", file=sys.stderr,
                  flush=True)
        return extra

    return run_routes(client, None, driver="expert" if driver == "expert" else "model",
                      instructions=instructions, report_dir=report_dir, progress=False,
                      max_steps=max_steps, sensor_spec=sensor_spec, route_m=route_m,
                      pairs=pairs, on_route=on_route, meta={"eval_driver": driver})


def _metrics(rep) -> dict:
    import numpy as np
    s = rep.summary()
    rs = rep.results
    out = {"ds": float(s["ds"]), "rc": float(s["rc"]), "is": float(s["is"]),
           "routes": int(s["routes"]), "completed": int(s["completed"]),
           "collisions": int(s["collisions"]), "off_lane_pct": float(s.get("off_lane_pct", 0.0))}
    for kind in ("turn", "exit"):
        js = [r.extra["junction"] for r in rs if r.extra.get("junction", {}).get("kind") == kind]
        out[f"{kind}_match"] = (float(np.mean([j["match"] for j in js])) if js else None)
        out[f"{kind}_routes"] = len(js)
    out["errors"] = sum(1 for r in rs if r.extra.get("error"))
    out["misleading_said"] = sum(int(r.extra.get("misleading_said", 0)) for r in rs)
    # how often the end-of-instruction flag fired in closed loop (it clears the LM's frames)
    out["end_fired"] = sum(int(r.extra.get("end_fired", 0)) for r in rs)
    at = [f for r in rs for f in r.extra.get("end_fired_at", ())]
    # … where: mid-manoeuvre (junction, ring, lane change: the context dropped while needed)
    # and within 10 m of where the instruction in force is done (firing where it should)
    out["end_fired_mid_manoeuvre"] = sum(bool(f["mid_manoeuvre"]) for f in at)
    out["end_fired_near_end"] = sum(f["to_end_m"] <= 10.0 for f in at)
    ms = [r.extra["server_total_ms_mean"] for r in rs if "server_total_ms_mean" in r.extra]
    if ms:
        out["server_ms_per_step"] = round(float(np.mean(ms)), 3)
    out["wall_s_per_route"] = round(float(np.mean([r.extra["wall_s"] for r in rs])), 3) \
        if rs else 0.0
    out["by_scenario"] = {n: {"ds": float(v["ds"]), "rc": float(v["rc"]), "is": float(v["is"]),
                              "routes": int(v["routes"]), "completed": int(v["completed"]),
                              "collisions": int(v["collisions"])}
                          for n, v in rep.by_scenario().items()}
    return out


def evaluate(checkpoint=None, split: str = "tiny", seed: int = 0, url: str | None = None,
             transport: str = "grpc", routes: int | None = None, floor: bool = True,
             expert: bool = True, report_dir=None, max_steps: int | None = None,
             route_m: float | None = None, scenarios=None, progress: bool = True, *,
             model: bool = True, threads: int | None = None, misleading: bool = False) -> dict:
    """Run the suite (see the module docstring) → {split: {"expert" | "model" | "floor":
    metrics, "model_ds_over_expert": float | None, "length_m": [shortest, longest route]},
    "meta": {checkpoint, url, transport, seed, route_seeds, splits, drivers, threads, model,
    wall_s, …}}.

    ``checkpoint`` (None: the default checkpoint) serves the model in-process unless ``url``
    names a running server (``transport`` grpc: "host:port", rest: "http://host:port").
    ``routes``: routes per scenario (default: the split's). ``model=False`` drives the expert
    only (no server, no checkpoint). Quick runs: ``max_steps`` ends each route after that many
    ticks, ``route_m`` replaces every route's length (no length check then), ``scenarios``
    replaces each split's scenario list. ``threads``: the in-process engine's torch threads
    (default DEFAULT_THREADS). ``misleading``: also drive the model with LMDrive's misleading
    instructions injected (impossible ones, each held 2 s; sim.drive's "misleading" mode), its
    own row. Raises FileNotFoundError when no checkpoint is found and
    ValueError for bad arguments or a route outside its split's length range."""
    t_start = time.perf_counter()
    _set_omp_policy()
    if transport not in ("grpc", "rest"):
        raise ValueError(f"transport: must be grpc or rest, got {transport!r}")
    splits = _splits(split)
    plan = []
    for sp in splits:
        pairs = split_routes(sp, seed, routes, scenarios)
        if route_m is None:
            lengths = verify_split_lengths(sp, pairs)
        else:
            lengths = None
        plan.append((sp, pairs, lengths))
    drivers = [d for d, on in (("expert", expert), ("model", model),
                               ("misleading", misleading and model), ("floor", floor and model))
               if on]
    if not drivers:
        raise ValueError("drivers: nothing to drive (expert, model and floor all off)")
    needs_server = any(d != "expert" for d in drivers)
    ckpt = None
    server = None
    client = None
    meta: dict = {"checkpoint": None, "url": url, "transport": transport if needs_server else None,
                  "seed": int(seed), "route_seeds": f"{SEED_BASE} + {SEED_STRIDE}*seed + k",
                  "splits": [sp.name for sp in splits], "drivers": drivers,
                  "max_steps": max_steps, "route_m": route_m}
    if needs_server:
        if url is None:
            ckpt = _resolve_checkpoint(checkpoint)
            meta["checkpoint"] = ckpt
            meta["threads"] = int(threads or DEFAULT_THREADS)
            if progress:
                print(f"[eval] starting the in-process server ({transport}) on {ckpt}, "
                      f"{meta['threads']} engine thread(s)", file=sys.stderr, flush=True)
            server = InProcessServer(ckpt, transport, threads=meta["threads"]).start()
            url_used = server.url
        else:
            url_used = url
            meta["checkpoint"] = str(checkpoint) if checkpoint else None
    out: dict = {}
    try:
        sensor_spec = None
        if needs_server:
            from sim.client import Client
            client = Client(url_used, transport=transport)
            info = client.model_info()
            sensor_spec = info.sensor_spec
            meta["model"] = {"preset": info.preset, "dtype": info.dtype,
                             "parameters": info.parameters}
        for sp, pairs, lengths in plan:
            rm = sp.route_m if route_m is None else route_m
            res: dict = {}
            driven: list[float] = []
            for d in drivers:
                rd = Path(report_dir) / sp.name / d if report_dir is not None else None
                instr = DRIVER_INSTRUCTIONS[d]
                if progress:
                    print(f"[eval] split {sp.name} ({sp.range_text()}), {d}: {len(pairs)} "
                          f"routes", file=sys.stderr, flush=True)
                rep = _drive(client, pairs, d, instr, sensor_spec, max_steps, rm, rd, progress,
                             f"{sp.name}/{d}")
                res[d] = _metrics(rep)
                driven = driven or [r.length_m for r in rep.results]
            m, e = res.get("model"), res.get("expert")
            res["model_ds_over_expert"] = (m["ds"] / e["ds"] if m and e and e["ds"] > 0
                                           else None)
            flat = [L for v in lengths.values() for L in v] if lengths else driven
            res["length_m"] = [round(min(flat), 2), round(max(flat), 2)]
            out[sp.name] = res
    finally:
        if client is not None:
            client.close()
        if server is not None:
            server.stop()
    meta["wall_s"] = round(time.perf_counter() - t_start, 3)
    out["meta"] = meta
    if report_dir is not None:
        Path(report_dir).mkdir(parents=True, exist_ok=True)
        (Path(report_dir) / "eval.json").write_text(json.dumps(out, indent=1))
    return out


# --- output ----------------------------------------------------------------------------------

def _f(v, spec: str, width: int) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:>{width}{spec}}"


def format_table(result: dict) -> str:
    """The paper-shaped table: rows expert (ceiling) / model / floor (no instruction), per
    split DS RC IS (+ turn / exit match where the split has such routes)."""
    splits = [k for k in result if k != "meta"]
    cols = {}
    for sp in splits:
        r = result[sp]
        any_d = next(r[d] for d in DRIVERS if d in r)
        c = ["DS", "RC", "IS"]
        if any_d.get("turn_routes"):
            c.append("turn")
        if any_d.get("exit_routes"):
            c.append("exit")
        cols[sp] = c
    W = 7
    first = 24

    def title(sp: str) -> str:
        n = next(result[sp][d] for d in DRIVERS if d in result[sp])["routes"]
        rng = SPLITS[sp].range_text() if sp in SPLITS else ""
        return f"{sp} {rng} ({n} routes)"
    head1 = f"{'':<{first}}" + "".join(f" | {title(sp):^{W * len(cols[sp])}}" for sp in splits)
    head2 = f"{'driver':<{first}}" + "".join(
        " | " + "".join(f"{c:>{W}}" for c in cols[sp]) for sp in splits)
    lines = [head1, head2, "-" * len(head2)]
    keys = {"DS": ("ds", ".1f"), "RC": ("rc", ".1f"), "IS": ("is", ".3f"),
            "turn": ("turn_match", ".0%"), "exit": ("exit_match", ".0%")}
    for d in DRIVERS:
        if not any(d in result[sp] for sp in splits):
            continue
        row = f"{DRIVER_LABELS[d]:<{first}}"
        for sp in splits:
            m = result[sp].get(d)
            row += " | " + "".join(_f(None if m is None else m.get(keys[c][0]), keys[c][1], W)
                                   for c in cols[sp])
        lines.append(row)
    lines.append("-" * len(head2))
    if any(result[sp].get("model_ds_over_expert") is not None for sp in splits):
        row = f"{'model DS / expert DS':<{first}}"
        for sp in splits:
            v = result[sp].get("model_ds_over_expert")
            row += " | " + _f(v, ".2f", W) + " " * (W * (len(cols[sp]) - 1))
        lines.append(row)
    for sp in splits:
        bits = [f"{d} {result[sp][d]['completed']}/{result[sp][d]['routes']} done, "
                f"{result[sp][d]['collisions']} coll"
                + (f", {result[sp][d]['errors']} errors" if result[sp][d].get("errors") else "")
                for d in DRIVERS if d in result[sp]]
        lines.append(f"{sp}: " + "; ".join(bits))
        m = result[sp].get("model")
        if m and "end_fired" in m:
            lines.append(f"{sp}: model's end flag fired {m['end_fired']}× "
                         f"({m.get('end_fired_near_end', 0)} within 10 m of the instruction's "
                         f"end, {m.get('end_fired_mid_manoeuvre', 0)} mid-manoeuvre)")
    meta = result.get("meta", {})
    base = SEED_BASE + SEED_STRIDE * int(meta.get("seed", 0))
    lines.append(f"checkpoint {meta.get('checkpoint') or meta.get('url') or '-'}, suite seed "
                 f"{meta.get('seed')} (route seeds {base} + k), {meta.get('wall_s', 0):.0f} s")
    return "\n".join(lines)


# --- command line ----------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="checkpoint directory (default: the default checkpoint,"
                                        " checkpoints/vldrive-mini; `make model` writes it)")
    p.add_argument("--split", default="tiny", choices=[*SPLITS, "all"])
    p.add_argument("--seed", type=int, default=0,
                   help=f"suite seed S: route seeds {SEED_BASE} + {SEED_STRIDE}*S + k")
    p.add_argument("--json", action="store_true", help="print only the JSON result")
    p.add_argument("--url", help="a running server (grpc: host:port, rest: http://host:port) "
                                 "instead of the in-process one")
    p.add_argument("--transport", default="grpc", choices=["grpc", "rest"])
    p.add_argument("--routes", type=int, default=None,
                   help="routes per scenario (default: tiny 4, short 3, long 4)")
    p.add_argument("--report-dir", help="per-route BEV PNGs + report.json per split/driver")
    p.add_argument("--no-floor", action="store_true", help="skip the empty-instruction floor")
    p.add_argument("--misleading", action="store_true",
                   help="also drive the model with LMDrive's misleading instructions injected "
                        "(its own row)")
    p.add_argument("--no-expert", action="store_true", help="skip the expert ceiling")
    p.add_argument("--no-model", action="store_true",
                   help="skip the model (and the floor): the expert only, no server")
    p.add_argument("--threads", type=int, default=None,
                   help=f"torch threads of the in-process engine (default {DEFAULT_THREADS})")
    p.add_argument("--max-steps", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--route-m", type=float, default=None, help=argparse.SUPPRESS)
    # screening a change that touches one scenario need not drive the whole split
    p.add_argument("--scenarios", default=None,
                   help="drive only these scenarios or groups of the split (comma-separated, "
                        "e.g. roundabout-exit-2,roundabout-exit-3); each route keeps the split's "
                        "length check")


def run(args) -> int:
    _set_omp_policy()
    try:
        result = evaluate(checkpoint=args.checkpoint, split=args.split, seed=args.seed,
                          url=args.url, transport=args.transport, routes=args.routes,
                          floor=not args.no_floor, expert=not args.no_expert,
                          report_dir=args.report_dir, max_steps=args.max_steps,
                          route_m=args.route_m, scenarios=args.scenarios, progress=True,
                          model=not args.no_model, threads=args.threads,
                          misleading=args.misleading)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result))
    return 0
