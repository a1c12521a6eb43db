#!/usr/bin/env python
"""The session journal's cost (issue 12): steps/s with the journal on vs off in the same run,
and the journal's bytes per step.

An in-process engine (vldrive-mini, random weights, synthetic sensors; one worker, one torch
thread — the same on both sides) steps V vehicles, each in its own thread, F frames each;
first with no state store, then journalling to a redis-server this script starts on a free
loopback port (no persistence). Alternating rounds (off, on, off, on, ...) so drift on a shared
machine hits both alike; the table gives the median of the rounds. Bytes per step: everything
the journal wrote (snapshots, deltas, kept answers) divided by the steps (the session creates'
snapshots included).

Usage: .venv/bin/python bench/journal.py [--vehicles 4] [--frames 40] [--rounds 2]
Writes bench/results/journal.md. Runs in about a minute on 2 shared cores.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from service.engine import Engine, StepInput  # noqa: E402
from service.metrics import Metrics  # noqa: E402
from service.settings import ServerSettings  # noqa: E402
from vldrive.config import VLDriveConfig  # noqa: E402
from vldrive.model import VLDrive  # noqa: E402
from vldrive.sensors import FrameInput, lidar_bytes, raw_image  # noqa: E402
from vldrive.tokenizer import default_tokenizer  # noqa: E402

PRESET = "vldrive-mini"


def start_redis():
    exe = shutil.which("redis-server")
    if exe is None:
        sys.exit("redis-server not installed (scripts/ensure-test-tools.sh installs it)")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = tempfile.mkdtemp(prefix="vldrive-bench-redis-")
    p = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--dir", d,
                          "--save", "", "--appendonly", "no"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import redis
    r = redis.Redis(port=port)
    for _ in range(200):
        try:
            r.ping()
            break
        except redis.ConnectionError:
            time.sleep(0.05)
    return p, f"redis://127.0.0.1:{port}/0", d


def frames(cfg, n):
    sn = cfg.sensors
    out = []
    for t in range(n):
        rng = np.random.default_rng(t)
        cams = {"front": raw_image(rng.integers(0, 256, (sn.front_height, sn.front_width, 3),
                                                dtype=np.uint8))}
        for v in ("left", "right", "rear"):
            cams[v] = raw_image(rng.integers(0, 256, (sn.side_height, sn.side_width, 3),
                                             dtype=np.uint8))
        pts = np.concatenate([rng.uniform(-25, 35, (4000, 1)), rng.uniform(-30, 30, (4000, 1)),
                              rng.uniform(-2.5, 1.0, (4000, 1)), rng.uniform(0, 1, (4000, 1))],
                             1).astype(np.float32)
        out.append(FrameInput(cameras=cams, lidar=lidar_bytes(pts), speed=3.0))
    return out


def run(model, tok, store, vehicles, fr, every):
    s = ServerSettings(preset=PRESET, warmup=False, workers=1, threads=1, max_wait_ms=2.0,
                       state_store=store, state_snapshot_every=every).validate()
    eng = Engine(model, tok, s, Metrics()).start()
    try:
        sids = [eng.create_session(None, f"car-{i}", "Turn left at the next intersection.")
                ["session_id"] for i in range(vehicles)]

        def drive(sid):
            for t, f in enumerate(fr):
                eng.step(sid, None, StepInput(t, 0.1 * t, f,
                                              notice="Watch the cyclist." if t == 5 else None)
                         ).result(60)
        warm = eng.create_session(None, "warm-up", "Follow the road.")["session_id"]
        for t in range(2):
            eng.step(warm, None, StepInput(t, 0, fr[t])).result(60)
        eng.close_session(warm, None)
        th = [threading.Thread(target=drive, args=(sid,)) for sid in sids]
        t0 = time.perf_counter()
        for t in th:
            t.start()
        for t in th:
            t.join()
        dt = time.perf_counter() - t0
        steps = vehicles * len(fr)
        written = eng.journal.bytes_written if eng.journal else 0
        return steps / dt, written / steps
    finally:
        eng.stop()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--snapshot-every", type=int, default=32)
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = VLDriveConfig.from_name(PRESET)
    model = VLDrive(cfg).eval()
    tok = default_tokenizer()
    fr = frames(cfg, a.frames)
    proc, url, d = start_redis()
    res = {"off": [], "on": []}
    bps = []
    try:
        for _ in range(a.rounds):
            res["off"].append(run(model, tok, None, a.vehicles, fr, a.snapshot_every)[0])
            sps, b = run(model, tok, url, a.vehicles, fr, a.snapshot_every)
            res["on"].append(sps)
            bps.append(b)
    finally:
        proc.terminate()
        proc.wait(10)
        shutil.rmtree(d, ignore_errors=True)
    off, on = statistics.median(res["off"]), statistics.median(res["on"])
    # one session's snapshot and one delta, for the table
    s = model.new_session()
    snap = len(s.to_record())
    lines = [
        "# Session journal: cost of `--state-store redis://…`",
        "",
        f"{datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores (shared), "
        f"torch {torch.__version__}; `bench/journal.py --vehicles {a.vehicles} --frames "
        f"{a.frames} --rounds {a.rounds} --snapshot-every {a.snapshot_every}`.",
        f"In-process engine, {PRESET} (random weights), fp32, 1 worker × 1 thread; "
        f"{a.vehicles} vehicles stepping concurrently, a notice at frame 5; local redis-server "
        "7 (no persistence).",
        "",
        "| journal | steps/s (median of rounds) | rounds | bytes / step |",
        "|---|---|---|---|",
        f"| off | {off:.1f} | {', '.join(f'{x:.1f}' for x in res['off'])} | 0 |",
        f"| on  | {on:.1f} | {', '.join(f'{x:.1f}' for x in res['on'])} | "
        f"{statistics.median(bps):,.0f} |",
        "",
        f"Throughput cost: {100 * (1 - on / off):+.1f} % (target ≤ 10 %).",
        "",
        f"Bytes per step: a delta (the frame's memory-bank features, its K/V rows when the frame "
        f"enters the LM cache, the controller's windows, the header) plus the kept answers "
        f"(last 4), plus a full snapshot (an empty session's is {snap:,} bytes; a full one "
        f"holds the whole memory bank and both cache buffers) every {a.snapshot_every} "
        f"versions. Redis holds per session at most one snapshot + {a.snapshot_every - 1} "
        "deltas.",
    ]
    out = ROOT / "bench" / "results" / "journal.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
