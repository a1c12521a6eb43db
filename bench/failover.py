#!/usr/bin/env python
"""The fleet behind HAProxy (deploy/fleet.py): what the session journal costs and what a
`kill -9` costs.

Every run starts the topology with real processes on this machine: redis-server, N
`vldrive serve` replicas (vldrive-tiny, random weights, `--checkpoint none`, 1 worker × 1
thread each unless told otherwise) and HAProxy, and drives V vehicles through the proxy with
the SDK (`sim.client.Client`, one thread per vehicle, half REST, half gRPC unary `Step`, JPEG
cameras at the sensor sizes GET /v1/model lists, 2,000 LiDAR points, closed loop: the next
frame as soon as the answer is in).

1. Journal off vs on, same load, same run, the two alternated (off, on, off, on, ...): answered
   steps/s, p50 / p99 step latency, through the proxy. "off" = the replicas without
   `--state-store` (no Redis; sessions die with their replica).
2. The journal's bytes per step: Redis's own counters over the "on" rounds (bytes the replicas
   sent to Redis per answered step, bytes read back per step; memory held per session).
3. kill -9: with the journal on, the replica that is home to the most sessions is killed
   mid-run, `--kills` times (restarted after each); per moved session, the time from the kill
   to its first answered step, and the retries it took (the proxy's, the SDK caller's).

`--soak S` instead: one S-second run through the proxy with a replica killed every
`--kill-every` seconds (round robin over the replicas, restarted once the proxy has it DOWN),
ending with the sessions checked one by one (0 lost = every session is there, its frame count
is every frame the vehicle sent) and the proxy's log scanned for 5xx; writes the soak report.

Usage:
  .venv/bin/python bench/failover.py                  # → bench/results/failover.md
  .venv/bin/python bench/failover.py --soak 180       # → bench/results/soak.md
"""
from __future__ import annotations

import argparse
import collections
import datetime
import os
import platform
import sys
import tempfile
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.fleet import Fleet, retried  # noqa: E402
from sim.client import Client, Frame, NotFound  # noqa: E402
from sim.load import synthetic_frames  # noqa: E402


@dataclass
class Vehicle:
    name: str
    transport: str
    frames: list
    sid: str = ""
    steps: int = 0
    latencies: list = field(default_factory=list)      # (answered at, seconds)
    errors: list = field(default_factory=list)

    def frame(self, k: int) -> Frame:
        fr = self.frames[k % len(self.frames)]
        return Frame(fr.cameras, fr.lidar, fr.speed, timestamp=0.1 * k)


def _client(f: Fleet, transport: str) -> Client:
    return (Client(f.rest_url, timeout=30) if transport == "rest"
            else Client(f.grpc_target, transport="grpc", timeout=30))


def open_session(f: Fleet, c: Client, v: Vehicle) -> str:
    """A session for v. With the journal, any replica serves it (its home rebuilds it on the
    first step). Without, only the replica that created it has it, and creates are balanced
    round robin while steps hash on the id: open until the id's home is its creator (GET
    through the proxy finds it), the others left to expire."""
    while True:
        sid = c.create_session("follow the road", vehicle_id=v.name).session_id
        if f.journal:
            return sid
        try:
            c.get_session(sid)
            return sid
        except NotFound:
            continue


def drive(f: Fleet, v: Vehicle, stop: threading.Event, period_s: float) -> None:
    try:
        with _client(f, v.transport) as c:          # the SDK's own step retries on
            v.sid = open_session(f, c, v)
            while not stop.is_set():
                t0 = time.monotonic()
                c.step(v.sid, v.steps, v.frame(v.steps))
                t1 = time.monotonic()
                v.latencies.append((t1, t1 - t0))
                v.steps += 1
                if period_s:
                    time.sleep(max(0.0, period_s - (t1 - t0)))
    except Exception as e:                           # noqa: BLE001 — reported
        v.errors.append(f"{type(e).__name__}: {e}")


def make_vehicles(f: Fleet, n: int) -> list[Vehicle]:
    with _client(f, "rest") as c:
        spec = c.model_info().sensor_spec
    return [Vehicle(f"v{i}", "rest" if i % 2 == 0 else "grpc",
                    synthetic_frames(spec, 6, seed=i, lidar_points=2000)) for i in range(n)]


class Load:
    """V vehicles driving through the proxy in threads until stop()."""

    def __init__(self, f: Fleet, vehicles: int, period_s: float = 0.0):
        self.f, self.stop_ev = f, threading.Event()
        self.vehicles = make_vehicles(f, vehicles)
        self.threads = [threading.Thread(target=drive, args=(f, v, self.stop_ev, period_s),
                                         daemon=True) for v in self.vehicles]

    def start(self) -> "Load":
        for t in self.threads:
            t.start()
        while any(not v.sid and not v.errors for v in self.vehicles):
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.stop_ev.set()
        for t in self.threads:
            t.join(60)

    def wait_steps(self, more: int, timeout: float = 60.0) -> None:
        target = [v.steps + more for v in self.vehicles]
        end = time.monotonic() + timeout
        while time.monotonic() < end and any(v.steps < t and not v.errors
                                             for v, t in zip(self.vehicles, target)):
            time.sleep(0.02)


def pct(xs, q) -> float:
    return float(np.percentile(xs, q)) if len(xs) else float("nan")


def sid_hash(sid: str) -> str:
    return str(zlib.crc32(sid.encode()))


def homes(f: Fleet, vehicles) -> dict[str, str]:
    last = {}
    for e in f.proxy_log_lines():
        last[e.get("sid")] = e.get("srv")
    return {v.name: last.get(sid_hash(v.sid)) for v in vehicles}


def kill_trial(f: Fleet, load: Load) -> dict:
    """kill -9 the replica home to the most sessions; per moved session: kill → first answer."""
    load.wait_steps(3)
    home = homes(f, load.vehicles)
    victim = collections.Counter(h for h in home.values() if h).most_common(1)[0][0]
    moved = [v for v in load.vehicles if home[v.name] == victim]
    n_log = len(f.proxy_log_lines())
    t_kill = time.monotonic()
    f.kill(int(victim[1:]))
    load.wait_steps(3)
    firsts = []
    for v in moved:
        after = [t for t, _ in v.latencies if t > t_kill]
        firsts.append(after[0] - t_kill if after else float("inf"))
    time.sleep(0.3)
    log = f.proxy_log_lines()[n_log:]
    # retried requests: the proxy's own (rc) and the SDK's re-sends (step requests beyond
    # the answers; ±1 for the requests in flight at either end of the window)
    retries = []
    for v in moved:
        entries = [e for e in log if e.get("sid") == sid_hash(v.sid)]
        answered = sum(1 for t, _ in v.latencies if t > t_kill)
        retries.append(sum(retried(e) for e in entries)
                       + max(0, sum(e["m"] == "POST" for e in entries) - answered - 1))
    t0 = time.monotonic()
    f.restart(int(victim[1:]))
    return {"victim": victim, "moved": len(moved), "first_answer_s": firsts,
            "retries": retries, "restart_s": time.monotonic() - t0}


def throughput_round(journal: bool, args, run_dir: Path) -> dict:
    with Fleet(replicas=args.replicas, run_dir=run_dir, journal=journal, warmup=True,
               workers=args.workers, threads=args.threads) as f:
        load = Load(f, args.vehicles).start()
        time.sleep(args.warmup_s)                  # sessions built, caches warm
        n0 = sum(v.steps for v in load.vehicles)
        lat0 = {v.name: len(v.latencies) for v in load.vehicles}
        r0 = f.redis_info("stats") if journal else None
        t0 = time.monotonic()
        time.sleep(args.round_s)
        n1 = sum(v.steps for v in load.vehicles)
        t1 = time.monotonic()
        r1 = f.redis_info("stats") if journal else None
        mem = f.redis_info("memory") if journal else None
        lats = [x for v in load.vehicles for _, x in v.latencies[lat0[v.name]:]]
        load.stop()
        errors = [e for v in load.vehicles for e in v.errors]
        out = {"journal": journal, "steps": n1 - n0, "seconds": t1 - t0,
               "steps_per_s": (n1 - n0) / (t1 - t0), "p50_ms": 1e3 * pct(lats, 50),
               "p99_ms": 1e3 * pct(lats, 99), "errors": errors,
               "proxy_5xx": sum(e["st"].startswith("5") for e in f.proxy_log_lines())}
        if journal:
            steps = max(1, n1 - n0)
            out["redis_in_per_step"] = (int(r1["total_net_input_bytes"])
                                        - int(r0["total_net_input_bytes"])) / steps
            out["redis_out_per_step"] = (int(r1["total_net_output_bytes"])
                                         - int(r0["total_net_output_bytes"])) / steps
            out["redis_mem_per_session"] = int(mem["used_memory"]) / args.vehicles
        return out


def run_failover(args) -> str:
    rounds = []
    base = Path(tempfile.mkdtemp(prefix="vldrive-failover-"))
    for r in range(args.rounds):
        for journal in (False, True):
            res = throughput_round(journal, args, base / f"round{r}-{'on' if journal else 'off'}")
            rounds.append(res)
            print(f"round {r} journal {'on ' if journal else 'off'}: "
                  f"{res['steps_per_s']:.1f} steps/s p50 {res['p50_ms']:.0f} ms "
                  f"p99 {res['p99_ms']:.0f} ms errors {len(res['errors'])}", flush=True)
    trials = []
    with Fleet(replicas=args.replicas, run_dir=base / "kills", warmup=True,
               workers=args.workers, threads=args.threads) as f:
        load = Load(f, args.vehicles, period_s=args.period_s).start()
        for _ in range(args.kills):
            trials.append(kill_trial(f, load))
            print(f"kill -9 {trials[-1]['victim']}: {trials[-1]['moved']} sessions moved, first "
                  f"answers {max(trials[-1]['first_answer_s']):.3f} s after", flush=True)
        load.stop()
        kill_errors = [e for v in load.vehicles for e in v.errors]
        kill_5xx = sum(e["st"].startswith("5") for e in f.proxy_log_lines())
    return report_failover(args, rounds, trials, kill_errors, kill_5xx)


def _machine() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} cores (shared), Python "
            f"{platform.python_version()}, {datetime.date.today().isoformat()}")


def report_failover(args, rounds, trials, kill_errors, kill_5xx) -> str:
    def agg(journal):
        rs = [r for r in rounds if r["journal"] == journal]
        return (np.mean([r["steps_per_s"] for r in rs]), np.mean([r["p50_ms"] for r in rs]),
                np.mean([r["p99_ms"] for r in rs]), sum(len(r["errors"]) for r in rs),
                sum(r["proxy_5xx"] for r in rs))
    off, on = agg(False), agg(True)
    ons = [r for r in rounds if r["journal"]]
    firsts = [x for t in trials for x in t["first_answer_s"]]
    retries = [x for t in trials for x in t["retries"]]
    lines = [
        "# Fleet failover: journal cost and kill -9 through HAProxy",
        "",
        f"`{' '.join(['.venv/bin/python', 'bench/failover.py'] + sys.argv[1:])}` — "
        f"{_machine()}.",
        "",
        f"Topology (deploy/fleet.py): redis-server + {args.replicas} × `vldrive serve "
        f"--preset vldrive-tiny --checkpoint none --workers {args.workers} --threads "
        f"{args.threads}` + HAProxy 2.6 (consistent hash on the session id), all on this "
        f"machine's loopback, sharing its cores with the load generator. {args.vehicles} "
        "vehicles through the proxy, half REST (protobuf bodies), half gRPC unary `Step`, JPEG "
        "cameras + 2,000 LiDAR points, closed loop (next frame when the answer is in).",
        "",
        "## Journal off vs on (same run, rounds alternated)",
        "",
        f"{args.rounds} rounds of {args.round_s:.0f} s each per mode, after {args.warmup_s:.0f} s "
        "of warm-up; means over the rounds.",
        "",
        "| journal | steps/s | p50 ms | p99 ms | errors | proxy 5xx |",
        "|---|---:|---:|---:|---:|---:|",
        f"| off | {off[0]:.1f} | {off[1]:.0f} | {off[2]:.0f} | {off[3]} | {off[4]} |",
        f"| on (`--state-store redis://…`) | {on[0]:.1f} | {on[1]:.0f} | {on[2]:.0f} | "
        f"{on[3]} | {on[4]} |",
        "",
        f"Throughput cost of the journal: **{100 * (1 - on[0] / off[0]):.1f} %** "
        f"(target ≤ 10 %); p99 {on[2] - off[2]:+.0f} ms.",
        "",
        "Per round:",
        "",
        "| round | journal | steps | steps/s | p50 ms | p99 ms |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for i, r in enumerate(rounds):
        lines.append(f"| {i // 2} | {'on' if r['journal'] else 'off'} | {r['steps']} | "
                     f"{r['steps_per_s']:.1f} | {r['p50_ms']:.0f} | {r['p99_ms']:.0f} |")
    lines += [
        "",
        "## The journal's bytes per step",
        "",
        "From Redis's own counters over the \"on\" rounds (`INFO stats` "
        "total_net_input_bytes / total_net_output_bytes, `INFO memory` used_memory):",
        "",
        "| bytes written to Redis per step | bytes read from Redis per step | Redis memory "
        "per session |",
        "|---:|---:|---:|",
        f"| {np.mean([r['redis_in_per_step'] for r in ons]):,.0f} | "
        f"{np.mean([r['redis_out_per_step'] for r in ons]):,.0f} | "
        f"{np.mean([r['redis_mem_per_session'] for r in ons]):,.0f} |",
        "",
        "Written: the step's journal delta (new K/V rows, memory-bank frame, controller "
        "windows, the answer) plus, every `--state-snapshot-every` versions, a full snapshot "
        "(service/journal.py); read: the version check before each step. Memory per session "
        "is Redis's whole used_memory divided by the sessions (an upper bound).",
        "",
        "## kill -9 of a replica mid-run",
        "",
        f"Journal on, {args.vehicles} vehicles at {1 / args.period_s:.0f} Hz each "
        f"(`--period-s {args.period_s}`); {len(trials)} times: kill -9 the replica home to the "
        "most sessions, wait for 3 more answers of every vehicle, restart it (same ports) and "
        "wait until the proxy has it UP.",
        "",
        "| kill | victim | sessions moved | kill → first answer of a moved session: max (s) | "
        "median (s) | retries per moved session (max) | restart → UP (s) |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for i, t in enumerate(trials):
        lines.append(f"| {i + 1} | {t['victim']} | {t['moved']} | {max(t['first_answer_s']):.3f} "
                     f"| {np.median(t['first_answer_s']):.3f} | {max(t['retries'])} | "
                     f"{t['restart_s']:.1f} |")
    lines += [
        "",
        f"Over all kills: time from kill -9 to the first answered step of a moved session "
        f"**max {max(firsts):.3f} s**, median {np.median(firsts):.3f} s (target ≤ 1 s); retried "
        f"requests per moved session ≤ {max(retries)}; client errors {len(kill_errors)}, proxy "
        f"5xx {kill_5xx}.",
        "",
        "How the time is spent: the step in flight on the killed replica comes back to HAProxy "
        "as a reset connection (`empty-response`), which it retries once on the next replica "
        "of the ring (`retry-on`, `option redispatch 1`); `observe layer4 ... on-error "
        "mark-down` takes the dead server out at that first failure, so later steps go "
        "straight to the new home, which rebuilds the session from the journal on its first "
        "step (snapshot + deltas) and answers.",
    ]
    if any(r["errors"] for r in rounds) or kill_errors:
        lines += ["", "Errors seen:", ""] + [f"- {e}" for r in rounds for e in r["errors"][:5]] \
            + [f"- {e}" for e in kill_errors[:5]]
    return "\n".join(lines) + "\n"


# ============================================================================ soak
def run_soak(args) -> str:
    base = Path(tempfile.mkdtemp(prefix="vldrive-soak-"))
    kills = []
    with Fleet(replicas=args.replicas, run_dir=base, warmup=True, workers=args.workers,
               threads=args.threads) as f:
        load = Load(f, args.vehicles, period_s=args.period_s).start()
        t_start = time.monotonic()
        nxt = 0
        while time.monotonic() - t_start < args.soak:
            wait = t_start + (len(kills) + 1) * args.kill_every - time.monotonic()
            if wait > 0 and time.monotonic() + wait - t_start < args.soak:
                time.sleep(wait)
            elif wait > 0:
                time.sleep(max(0.0, args.soak - (time.monotonic() - t_start)))
                break
            i = nxt % args.replicas
            nxt += 1
            t_kill = time.monotonic()
            f.kill(i)
            down_s = f.wait_servers("DOWN", names=[f.nodes[i].name])
            time.sleep(1.0)                           # let the moved sessions step elsewhere
            firsts = []
            for v in load.vehicles:
                after = [t for t, _ in v.latencies if t > t_kill]
                if after:
                    firsts.append(after[0] - t_kill)
            f.restart(i)
            kills.append({"at_s": t_kill - t_start, "replica": f.nodes[i].name,
                          "down_s": down_s, "first_answer_max_s": max(firsts, default=0.0),
                          "back_up_s": time.monotonic() - t_kill})
            print(f"t={kills[-1]['at_s']:.0f}s kill -9 {f.nodes[i].name}: DOWN in "
                  f"{down_s:.2f} s, back UP {kills[-1]['back_up_s']:.1f} s after the kill",
                  flush=True)
        duration = time.monotonic() - t_start
        load.stop()
        lost = []
        with _client(f, "rest") as c:
            for v in load.vehicles:
                try:
                    s = c.get_session(v.sid)
                    if s.frames_seen != v.steps:
                        lost.append(f"{v.name}: {s.frames_seen} frames on the server, "
                                    f"{v.steps} sent")
                except Exception as e:              # noqa: BLE001 — a lost session
                    lost.append(f"{v.name}: {type(e).__name__}: {e}")
        log = f.proxy_log_lines()
        statuses = collections.Counter(e["st"] for e in log)
        proxy_retries = sum(retried(e) for e in log)
        # the SDK's re-sends: step requests that reached the proxy beyond the steps answered
        posts = collections.Counter(e.get("sid") for e in log if e.get("m") == "POST")
        sdk_resends = sum(max(0, posts[sid_hash(v.sid)] - v.steps) for v in load.vehicles)
    steps = sum(v.steps for v in load.vehicles)
    lats = [x for v in load.vehicles for _, x in v.latencies]
    errors = [e for v in load.vehicles for e in v.errors]
    n5 = sum(n for s, n in statuses.items() if s.startswith("5"))
    lines = [
        "# Soak: replicas killed under load, through HAProxy",
        "",
        f"`{' '.join(['.venv/bin/python', 'bench/failover.py'] + sys.argv[1:])}` — "
        f"{_machine()}.",
        "",
        f"redis-server + {args.replicas} × `vldrive serve --preset vldrive-tiny --checkpoint "
        f"none --workers {args.workers} --threads {args.threads} --state-store redis://…` + "
        f"HAProxy 2.6 (deploy/fleet.py); {args.vehicles} vehicles (half REST, half gRPC "
        f"unary) at {1 / args.period_s:.0f} Hz each for {duration:.0f} s; every "
        f"{args.kill_every:.0f} s one replica (round robin) is killed with SIGKILL and "
        "restarted once the proxy has it DOWN.",
        "",
        "## Result",
        "",
        "| duration | steps answered | steps/s | p50 ms | p99 ms | kills | sessions lost | "
        "client errors | proxy 5xx | proxy retries | SDK re-sends |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {duration:.0f} s | {steps} | {steps / duration:.1f} | {1e3 * pct(lats, 50):.0f} | "
        f"{1e3 * pct(lats, 99):.0f} | {len(kills)} | **{len(lost)}** | {len(errors)} | "
        f"**{n5}** | {proxy_retries} | {sdk_resends} |",
        "",
        "A session counts as lost unless GET /v1/sessions/{id} through the proxy answers it with "
        "`frames_seen` equal to the frames its vehicle was answered for. Proxy statuses: "
        + ", ".join(f"{s}: {n}" for s, n in sorted(statuses.items())) + ".",
        "",
        "## Kills",
        "",
        "| t (s) | replica | kill → DOWN in the proxy (s) | kill → first answer of every "
        "vehicle, max (s) | kill → back UP (s) |",
        "|---:|---|---:|---:|---:|",
    ] + [f"| {k['at_s']:.0f} | {k['replica']} | {k['down_s']:.2f} | {k['first_answer_max_s']:.3f}"
         f" | {k['back_up_s']:.1f} |" for k in kills]
    if lost or errors:
        lines += ["", "Lost sessions / errors:", ""] + [f"- {x}" for x in (lost + errors)[:20]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--replicas", type=int, default=3)
    p.add_argument("--vehicles", type=int, default=12)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=2, help="journal off/on rounds (alternated)")
    p.add_argument("--round-s", type=float, default=15.0)
    p.add_argument("--warmup-s", type=float, default=4.0)
    p.add_argument("--kills", type=int, default=3)
    p.add_argument("--period-s", type=float, default=0.1,
                   help="a vehicle's frame period in the kill and soak runs (0.1: 10 Hz)")
    p.add_argument("--soak", type=float, default=0.0, help="seconds; 0: the failover benchmark")
    p.add_argument("--kill-every", type=float, default=60.0)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.soak:
        text = run_soak(args)
        out = args.out or ROOT / "bench" / "results" / "soak.md"
    else:
        text = run_failover(args)
        out = args.out or ROOT / "bench" / "results" / "failover.md"
    out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
