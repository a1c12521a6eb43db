#!/usr/bin/env python
"""Fleet capacity of one `vldrive serve` replica: how many vehicles at 10 Hz it holds.

For each server configuration this starts `vldrive serve` as its own process (the shipped
checkpoint unless told otherwise) and drives N vehicles open-loop over gRPC from this one
light client process (the SDK's `sim.client.AsyncClient`: asyncio, one channel, unary `Step`
with pre-serialised bodies; errors counted under the SDK's codes):

* every vehicle's frames are due at fixed times (10 Hz, phases spread over the period);
  latency is measured from each frame's DUE time, not from when it was sent, so a server that
  falls behind is charged for the wait (no coordinated omission). A vehicle sends its next
  frame as soon as its previous one is answered if that frame is already due.
* requests are built and serialised before the clock starts: per distinct frame one serialised
  sensor message (4 JPEG q90 cameras at the native sizes GET /v1/model lists, 20,000 LiDAR
  points) and per (vehicle, frame) a serialised header (session, frame index); the wire body is
  their concatenation (protobuf merges concatenated messages), one memcpy at send time.
* per N: offered and answered frames/s, p50 / p99 latency (unanswered or failed frames count
  as infinitely late), mean batch (the server's `batch_size`), server and client CPU (cores).
  Capacity = the largest N with p99 ≤ 100 ms and ≥ 98 % answered; the ramp stops after the
  first N that misses by a wide margin.

In the same run: the same ramp against `--max-batch 1` (the baseline), this machine's fp32 and
bf16 matmul GFLOP/s (2048³), the model's GFLOP per frame (torch's flop counter: encoder +
step), and the achieved share of the bf16 peak at the capacity load.

Usage:
  .venv/bin/python bench/capacity.py                        # default model, fp32 + bf16 + paper
  .venv/bin/python bench/capacity.py --configs fp32 --ramp 1,4,8,16
Writes bench/results/capacity.md and bench/results/capacity.json.
"""
from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import math
import os
import platform
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy as np  # noqa: E402
from procs import terminate  # noqa: E402

P99_LIMIT_MS = 100.0
MIN_ANSWERED = 0.98
PERIOD_S = 0.1


# ----------------------------------------------------------------------------- server process
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def self_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


@dataclass
class ServerConfig:
    name: str
    args: list[str]                    # extra `vldrive serve` flags
    env: dict = field(default_factory=dict)
    ramp: list[int] = field(default_factory=list)


class Server:
    def __init__(self, cfg: ServerConfig, logdir: Path):
        self.cfg = cfg
        self.grpc_port, self.http_port = free_port(), free_port()
        self.log_path = logdir / f"server-{cfg.name}.log"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 600.0) -> float:
        from sim.client import Client
        args = [sys.executable, "-m", "apps.cli", "serve", "--grpc-port", str(self.grpc_port),
                "--http-port", str(self.http_port), "--log-level", "warning",
                "--max-sessions", "1024", "--queue-size", "1024", *self.cfg.args]
        env = {**os.environ, **self.cfg.env}
        self._log = open(self.log_path, "wb")
        t0 = time.monotonic()
        self.proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        with Client(f"127.0.0.1:{self.grpc_port}", "grpc", timeout=1.0) as c:
            while time.monotonic() - t0 < timeout:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"server {self.cfg.name} exited: {self.tail()}")
                if c.ready():                  # the health service says SERVING
                    return time.monotonic() - t0
                time.sleep(0.25)
        raise RuntimeError(f"server {self.cfg.name} not ready after {timeout:.0f} s")

    def stop(self) -> None:
        if self.proc:
            terminate(self.proc)
        self._log.close()

    def tail(self, n: int = 3000) -> str:
        return self.log_path.read_text(errors="replace")[-n:]


# ----------------------------------------------------------------------------- the client
@dataclass
class StepStats:
    n_vehicles: int
    offered: int = 0
    answered: int = 0
    completed: int = 0                 # answers received inside the window, whenever due
    errors: dict = field(default_factory=dict)
    latencies_ms: list = field(default_factory=list)
    batches: list = field(default_factory=list)
    server_cpu: float = float("nan")
    client_cpu: float = float("nan")
    window_s: float = 0.0

    def summary(self) -> dict:
        lat = np.asarray(self.latencies_ms, dtype=np.float64)
        missing = self.offered - len(lat)
        full = np.concatenate([lat, np.full(max(missing, 0), np.inf)]) if self.offered else lat
        p50 = float(np.percentile(full, 50)) if full.size else float("nan")
        p99 = float(np.percentile(full, 99)) if full.size else float("nan")
        share = self.answered / self.offered if self.offered else 0.0
        return {
            "vehicles": self.n_vehicles, "offered_fps": self.offered / self.window_s,
            "answered_fps": self.answered / self.window_s, "answered_share": share,
            "completed_fps": self.completed / self.window_s,
            "p50_ms": p50, "p99_ms": p99,
            "mean_batch": float(np.mean(self.batches)) if self.batches else float("nan"),
            "server_cpu_cores": self.server_cpu, "client_cpu_cores": self.client_cpu,
            "errors": dict(self.errors),
            "ok": bool(share >= MIN_ANSWERED and p99 <= P99_LIMIT_MS),
        }


def build_frames(spec: dict, n: int, points: int) -> list[bytes]:
    from sim.load import encode_sensors, synthetic_frames
    return [encode_sensors(f) for f in synthetic_frames(spec, n, seed=0, lidar_points=points)]


async def run_load(target: str, frames: list[bytes], n_vehicles: int, duration_s: float,
                   warmup_s: float, server_pid: int, instruction: str) -> StepStats:
    from sim.client import AsyncClient, Frame, VLDriveError, step_request
    # the SDK over one gRPC channel; its timeout (5 s) is each request's
    async with AsyncClient(target, "grpc", timeout=5.0) as client:
        sids = [(await client.create_session(instruction, vehicle_id=f"veh-{i}")).session_id
                for i in range(n_vehicles)]
        n_frames = int(round((warmup_s + duration_s) / PERIOD_S))
        # everything the clock must not pay for, built now: one header per (vehicle, frame)
        no_sensors = Frame(cameras={}, lidar=None, speed=0.0)
        heads = [[step_request(sid, k, no_sensors, deadline_ms=1000.0).SerializeToString()
                  for k in range(n_frames)] for sid in sids]
        st = StepStats(n_vehicles)
        loop = asyncio.get_running_loop()
        t0 = loop.time() + 0.5
        t_meas, t_end = t0 + warmup_s, t0 + warmup_s + duration_s

        async def vehicle(i: int) -> None:
            phase = PERIOD_S * i / n_vehicles
            for k in range(n_frames):
                due = t0 + phase + k * PERIOD_S
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                counted = t_meas <= due < t_end
                body = heads[i][k] + frames[(k + i) % len(frames)]
                try:
                    r = await client.step_msg(body)
                    if t_meas <= loop.time() < t_end:
                        st.completed += 1
                except VLDriveError as e:
                    if counted:
                        st.errors[e.code] = st.errors.get(e.code, 0) + 1
                        st.offered += 1
                    continue
                if counted:
                    st.offered += 1
                    st.answered += 1
                    st.latencies_ms.append((loop.time() - due) * 1000.0)
                    st.batches.append(r.batch_size)

        cpu0_s, cpu0_c, w0 = proc_cpu_s(server_pid), self_cpu_s(), None

        async def meter() -> None:
            nonlocal cpu0_s, cpu0_c, w0
            await asyncio.sleep(max(0.0, t_meas - loop.time()))
            cpu0_s, cpu0_c, w0 = proc_cpu_s(server_pid), self_cpu_s(), time.monotonic()
            await asyncio.sleep(max(0.0, t_end - loop.time()))
            wall = time.monotonic() - w0
            st.server_cpu = (proc_cpu_s(server_pid) - cpu0_s) / wall
            st.client_cpu = (self_cpu_s() - cpu0_c) / wall

        await asyncio.gather(meter(), *(vehicle(i) for i in range(n_vehicles)))
        st.window_s = duration_s
        for sid in sids:
            try:
                await client.close_session(sid)
            except VLDriveError:
                pass
    return st


def model_spec(target: str) -> dict:
    from sim.client import Client
    with Client(target, "grpc", timeout=30.0) as c:
        m = c.model_info()
    return {"preset": m.preset, "dtype": m.dtype, "parameters": m.parameters,
            "sensor_spec": m.sensor_spec, "limits": m.limits}


def ramp_server(cfg: ServerConfig, logdir: Path, duration: float, warmup: float, points: int,
                log) -> dict:
    srv = Server(cfg, logdir)
    startup = srv.start()
    try:
        target = f"127.0.0.1:{srv.grpc_port}"
        info = model_spec(target)
        frames = build_frames(info["sensor_spec"], 8, points)
        rows = []
        for n in cfg.ramp:
            st = asyncio.run(run_load(target, frames, n, duration, warmup, srv.proc.pid,
                                      "Turn left at the next intersection."))
            row = st.summary()
            rows.append(row)
            log(f"  {cfg.name:>14} N={n:3d}  offered {row['offered_fps']:6.1f}/s  answered "
                f"{row['answered_fps']:6.1f}/s ({100 * row['answered_share']:5.1f}%)  completed "
                f"{row['completed_fps']:6.1f}/s  p50 "
                f"{row['p50_ms']:7.1f}  p99 {row['p99_ms']:7.1f} ms  batch {row['mean_batch']:5.2f}"
                f"  server {row['server_cpu_cores']:.2f} client {row['client_cpu_cores']:.2f} "
                f"cores {'ok' if row['ok'] else ''} {row['errors'] or ''}")
            # far past the knee: the rest of the ramp only measures a growing backlog
            if row["answered_share"] < 0.8 or row["p99_ms"] > 5 * P99_LIMIT_MS:
                break
        ok = [r["vehicles"] for r in rows if r["ok"]]
        return {"name": cfg.name, "args": cfg.args, "env": cfg.env, "startup_s": startup,
                "model": {k: info[k] for k in ("preset", "dtype", "parameters")},
                "rows": rows, "capacity": max(ok) if ok else 0}
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- in-process numbers
def machine_peaks() -> dict:
    import torch
    from model_step import machine_numbers
    torch.set_num_threads(os.cpu_count() or 1)
    m = machine_numbers()
    return {"fp32_gflops": m["matmul_2048_fp32_gflops"], "bf16_gflops": m["matmul_2048_bf16_gflops"]}


def counted_flops(fn) -> float:
    """torch's flop counter cannot see oneDNN's fused convolution op: count the fast path
    with its convolutions run as plain F.conv2d (the same convolutions on the same shapes)."""
    import vldrive.fast_encoder as fe
    from model_step import count_flops
    packed, fe._MKLDNN = fe._MKLDNN, False
    try:
        return count_flops(fn)[0]
    finally:
        fe._MKLDNN = packed


def gflop_per_frame(checkpoint: str, dtype: str) -> dict:
    """The shipped model's GFLOP per frame (torch's flop counter: matmuls, convolutions,
    attention): the eager encoder (what the model defines) and the fast encoder (what the
    server computes: it skips the LiDAR cells the crop throws away), + one step at a full
    window. The share of the machine's peak is taken on what is computed."""
    import torch
    from model_step import count_flops
    from vldrive.checkpoint import load_checkpoint
    from vldrive.synthetic import synthetic_sensors
    model, tok = load_checkpoint(checkpoint, dtype=dtype)
    x = synthetic_sensors(model.cfg.encoder, 1, points=20000)
    st = model.new_state()
    with torch.inference_mode():
        model.set_instruction(st, tok.encode("Turn left at the next intersection."))
        f = model.encode(x)
        eager, _ = count_flops(lambda: model.encode(x))
        model.use_fast_encoder()
        fast = counted_flops(lambda: model.encode(x))
        for _ in range(2 * model.cfg.frame_window):              # fill the window
            model.step([st], f)
        step, _ = count_flops(lambda: model.step([st.clone()], f))
    return {"encoder_gflop": eager / 1e9, "fast_encoder_gflop": fast / 1e9,
            "step_gflop": step / 1e9, "model_gflop": (eager + step) / 1e9,
            "frame_gflop": (fast + step) / 1e9}


def paper_preset_latency(preset: str, dtype: str, batches=(1, 8), reps: int = 3) -> dict:
    """In-process encoder + step per frame at batch 1 and 8, random weights, fast encoder;
    and the GFLOP of one frame (encoder + step with the instruction and the frames before)."""
    import torch
    from model_step import build_model, calibrate_scorer, count_flops
    from vldrive.synthetic import synthetic_sensors
    torch.set_num_threads(os.cpu_count() or 1)
    model, build_s = build_model(preset)
    model = model.to(torch.bfloat16 if dtype == "bf16" else torch.float32).eval()
    model.use_fast_encoder()
    out = {"preset": preset, "dtype": dtype, "build_s": build_s}
    with torch.inference_mode():
        x1 = synthetic_sensors(model.cfg.encoder, 1, points=20000)
        calibrate_scorer(model, [model.encode(x1)])
        for B in batches:
            x = synthetic_sensors(model.cfg.encoder, B, points=20000)
            states = [model.new_state() for _ in range(B)]
            for s in states:
                model.set_instruction(s, list(range(1, 13)))
            enc_t, step_t = [], []
            for r in range(reps + 1):
                t = time.perf_counter()
                f = model.encode(x)
                t1 = time.perf_counter()
                model.step(states, f)
                t2 = time.perf_counter()
                if r:
                    enc_t.append(t1 - t)
                    step_t.append(t2 - t1)
            e, s = float(np.median(enc_t)), float(np.median(step_t))
            out[f"b{B}"] = {"encoder_ms": 1e3 * e, "step_ms": 1e3 * s,
                            "frame_ms": 1e3 * (e + s) / B, "fps": B / (e + s)}
        enc = counted_flops(lambda: model.encode(x1))
        f1 = model.encode(x1)
        step, _ = count_flops(lambda: model.step([states[0].clone()], f1))
        out["gflop"] = {"fast_encoder_gflop": enc / 1e9, "step_gflop": step / 1e9,
                        "frame_gflop": (enc + step) / 1e9}
    del model
    return out


# ----------------------------------------------------------------------------- report
def fmt(x, nd=1) -> str:
    if isinstance(x, float) and (math.isnan(x) or math.isinf(x)):
        return "∞" if isinstance(x, float) and math.isinf(x) else "—"
    return f"{x:.{nd}f}"


def markdown(res: dict) -> str:
    L = ["# Fleet capacity of one replica (vehicles at 10 Hz)", ""]
    m = res["meta"]
    if m.get("note"):
        L += [f"- note: {m['note']}"]
    L += [f"- date: {m['date']}", f"- command: `{m['command']}`",
          f"- machine: {m['machine']}; client (this script, one process) and server on the "
          f"same {m['cores']} cores",
          f"- load: N vehicles open-loop at 10 Hz over gRPC unary `Step`, {m['duration_s']:.0f} s "
          f"measured after {m['warmup_s']:.0f} s warm-up per N; JPEG q90 cameras at native size, "
          f"{m['points']} LiDAR points; latency from each frame's due time",
          f"- capacity = largest N with p99 ≤ {P99_LIMIT_MS:.0f} ms and ≥ "
          f"{100 * MIN_ANSWERED:.0f}% answered (unanswered frames count as infinitely late)",
          "- GFLOP / frame (torch's flop counter; matmuls, convolutions, attention): the shipped "
          f"model {res['gflop']['fp32']['model_gflop']:.3f} (encoder "
          f"{res['gflop']['fp32']['encoder_gflop']:.3f} + step {res['gflop']['fp32']['step_gflop']:.3f} at "
          "a full window); the server's fast encoder computes "
          f"{res['gflop']['fp32']['fast_encoder_gflop']:.3f} of the encoder's "
          f"{res['gflop']['fp32']['encoder_gflop']:.3f} (it skips cells the BEV crop drops): shares "
          "of the peak below are of what is computed",
          f"- machine peak (2048³ matmul, {m['cores']} threads): fp32 "
          f"{res['peaks']['fp32_gflops']:.0f} GFLOP/s, bf16 {res['peaks']['bf16_gflops']:.0f} GFLOP/s",
          ""]
    L += ["## Capacity", "",
          "| config | server flags | capacity (vehicles) | answered frames/s at capacity | "
          "GFLOP / frame computed | achieved GFLOP/s | share of bf16 peak | share of fp32 peak | "
          "most frames/s completed in a ramp step (share of bf16 peak) |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["servers"]:
        cap = r["capacity"]
        row = next((x for x in r["rows"] if x["vehicles"] == cap), None)
        g = r.get("gflop", {}).get("frame_gflop", float("nan"))
        fps = row["answered_fps"] if row else 0.0
        ach = fps * g
        top = max((x.get("completed_fps", x["answered_fps"]) for x in r["rows"]), default=0.0)
        L.append(f"| {r['name']} | `{' '.join(r['args'])}` {' '.join(f'{k}={v}' for k, v in r['env'].items())} "
                 f"| **{cap}** | {fmt(fps)} | {fmt(g, 3)} | {fmt(ach)} | "
                 f"{fmt(100 * ach / res['peaks']['bf16_gflops'])}% | "
                 f"{fmt(100 * ach / res['peaks']['fp32_gflops'])}% | "
                 f"{fmt(top)} ({fmt(100 * top * g / res['peaks']['bf16_gflops'])}%) |")
    L += ["", "answered = frames DUE in the measured window that were answered (at any time); "
          "completed = answers RECEIVED in the window (the server's throughput).", ""]
    L += ["", "## Ramps", "",
          "| config | N | offered /s | answered /s | answered | completed /s | p50 ms | p99 ms | "
          "mean batch | server CPU cores | server CPU ms / frame | client CPU cores | errors |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in res["servers"]:
        for x in r["rows"]:
            L.append(f"| {r['name']} | {x['vehicles']}{' ✓' if x['ok'] else ''} | "
                     f"{fmt(x['offered_fps'])} | {fmt(x['answered_fps'])} | "
                     f"{fmt(100 * x['answered_share'])}% | {fmt(x.get('completed_fps', float('nan')))} | "
                     f"{fmt(x['p50_ms'])} | {fmt(x['p99_ms'])} | "
                     f"{fmt(x['mean_batch'], 2)} | {fmt(x['server_cpu_cores'], 2)} | "
                     f"{fmt(1e3 * x['server_cpu_cores'] / max(x.get('completed_fps', x['answered_fps']), 1e-9))} | "
                     f"{fmt(x['client_cpu_cores'], 2)} | "
                     f"{', '.join(f'{k} {v}' for k, v in x['errors'].items()) or ''} |")
    if res.get("paper"):
        L += ["", "## Paper presets in-process (random weights, fast encoder)", "",
              "| preset | dtype | batch | encoder ms | step ms | ms / frame | frames/s |",
              "|---|---|---:|---:|---:|---:|---:|"]
        for p in res["paper"]:
            for B in (1, 8):
                b = p.get(f"b{B}")
                if b:
                    L.append(f"| {p['preset']} | {p['dtype']} | {B} | {fmt(b['encoder_ms'])} | "
                             f"{fmt(b['step_ms'])} | {fmt(b['frame_ms'])} | {fmt(b['fps'])} |")
    L += targets(res)
    base = {r["name"]: r["capacity"] for r in res["servers"]}
    if "fp32" in base and "fp32-max-batch-1" in base:
        L += ["", f"Batching: capacity {base['fp32']} vs {base['fp32-max-batch-1']} with "
                  f"`--max-batch 1` (×{base['fp32'] / max(base['fp32-max-batch-1'], 1):.1f})."]
    return "\n".join(L) + "\n"


def targets(res: dict) -> list[str]:
    """Issue 10's targets against this run's figures."""
    cap = {r["name"]: r for r in res["servers"]}
    peak = res["peaks"]["bf16_gflops"]

    def share(name):
        r = cap.get(name)
        if not r:
            return float("nan")
        row = next((x for x in r["rows"] if x["vehicles"] == r["capacity"]), None)
        return 100 * (row["answered_fps"] if row else 0) * r["gflop"]["frame_gflop"] / peak

    L = ["", "## Targets (issue 10)", "",
         "| target | measured | met |", "|---|---|---|"]
    for name in ("fp32", "bf16"):
        if name in cap:
            c = cap[name]["capacity"]
            L.append(f"| default model ({name}): ≥ 16 vehicles at 10 Hz | {c} | "
                     f"{'yes' if c >= 16 else 'no'} |")
            b = cap.get(f"{name}-max-batch-1")
            if b:
                L.append(f"| {name}: ≥ 4× the `--max-batch 1` capacity | {c} vs {b['capacity']} | "
                         f"{'yes' if c >= 4 * max(b['capacity'], 1) else 'no'} |")
            L.append(f"| {name}: ≥ 25% of the bf16 matmul rate at the capacity load | "
                     f"{fmt(share(name))}% | {'yes' if share(name) >= 25 else 'no'} |")
    for p in res.get("paper", []):
        b1, b8 = p.get("b1", {}), p.get("b8", {})
        L.append(f"| {p['preset']} bf16: ≤ 150 ms / frame at batch 1; ≥ 15 frames/s at batch 8 | "
                 f"{fmt(b1.get('frame_ms', float('nan')))} ms; {fmt(b8.get('fps', float('nan')))} /s | "
                 f"{'yes' if b1.get('frame_ms', 1e9) <= 150 and b8.get('fps', 0) >= 15 else 'no'} |")
    L += ["", "Where the time goes, what was tried and what would move the missed targets: "
              "`bench/results/capacity_analysis.md`."]
    return L


CONFIGS = {
    "fp32": lambda: ServerConfig("fp32", ["--dtype", "fp32"]),
    "fp32-max-batch-1": lambda: ServerConfig("fp32-max-batch-1",
                                             ["--dtype", "fp32", "--max-batch", "1"]),
    "bf16": lambda: ServerConfig("bf16", ["--dtype", "bf16"]),
    "bf16-max-batch-1": lambda: ServerConfig("bf16-max-batch-1",
                                             ["--dtype", "bf16", "--max-batch", "1"]),
    "fp32-eager": lambda: ServerConfig("fp32-eager", ["--dtype", "fp32", "--no-fast-encoder"]),
    # the server's defaults before issue 10 (eager encoder, one 2-thread worker, PASSIVE);
    # the LM path's rewrite cannot be switched off, so this is an upper bound of "before"
    "fp32-before": lambda: ServerConfig("fp32-before",
                                        ["--dtype", "fp32", "--no-fast-encoder", "--workers",
                                         "1", "--threads", "2"], {"OMP_WAIT_POLICY": "PASSIVE"}),
    # thread layouts (the default is whatever `vldrive serve` picks; these pin one each)
    "fp32-w1t2-passive": lambda: ServerConfig("fp32-w1t2-passive",
                                              ["--dtype", "fp32", "--workers", "1", "--threads", "2"],
                                              {"OMP_WAIT_POLICY": "PASSIVE"}),
    "fp32-w1t2-active": lambda: ServerConfig("fp32-w1t2-active",
                                             ["--dtype", "fp32", "--workers", "1", "--threads", "2"],
                                             {"OMP_WAIT_POLICY": "ACTIVE"}),
    "fp32-w2t1": lambda: ServerConfig("fp32-w2t1",
                                      ["--dtype", "fp32", "--workers", "2", "--threads", "1"]),
    "bf16-w1t2-passive": lambda: ServerConfig("bf16-w1t2-passive",
                                              ["--dtype", "bf16", "--workers", "1", "--threads", "2"],
                                              {"OMP_WAIT_POLICY": "PASSIVE"}),
    "bf16-w2t1": lambda: ServerConfig("bf16-w2t1",
                                      ["--dtype", "bf16", "--workers", "2", "--threads", "1"]),
    "tinyllama-bf16": lambda: ServerConfig(
        "tinyllama-bf16", ["--checkpoint", "none", "--preset", "vldrive-tinyllama",
                           "--dtype", "bf16"]),
}


def paper_gflop(preset: str) -> dict:
    import torch
    from model_step import build_model, calibrate_scorer, count_flops
    from vldrive.synthetic import synthetic_sensors
    model, _ = build_model(preset)
    model = model.to(torch.bfloat16).eval()
    model.use_fast_encoder()
    with torch.inference_mode():
        x1 = synthetic_sensors(model.cfg.encoder, 1, points=20000)
        calibrate_scorer(model, [model.encode(x1)])
        st = model.new_state()
        model.set_instruction(st, list(range(1, 13)))
        enc = counted_flops(lambda: model.encode(x1))
        f1 = model.encode(x1)
        step, _ = count_flops(lambda: model.step([st], f1))
    return {"fast_encoder_gflop": enc / 1e9, "step_gflop": step / 1e9,
            "frame_gflop": (enc + step) / 1e9}


def recount(out: Path) -> int:
    """Re-count the GFLOP figures of a finished run (the counting, not the timings)."""
    import torch
    from vldrive.config import default_checkpoint
    torch.set_num_threads(os.cpu_count() or 1)
    res = json.loads(Path(str(out) + ".json").read_text())
    ckpt = default_checkpoint()
    gf = {dt: gflop_per_frame(ckpt, dt) for dt in ("fp32", "bf16")}
    for p in res.get("paper", []):
        p["gflop"] = gf[p["preset"]] = paper_gflop(p["preset"])
    res["gflop"] = gf
    for r in res["servers"]:
        r["gflop"] = gf.get("vldrive-tinyllama" if "tinyllama" in r["name"] else
                            "bf16" if "bf16" in r["name"] else "fp32", {})
    Path(str(out) + ".json").write_text(json.dumps(res, indent=1))
    Path(str(out) + ".md").write_text(markdown(res))
    print(f"rewrote {out}.md")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", default="fp32,fp32-max-batch-1,fp32-before,bf16,"
                                        "bf16-max-batch-1,fp32-w1t2-passive,fp32-w1t2-active,"
                                        "tinyllama-bf16")
    p.add_argument("--ramp", default="1,2,3,4,6,8,12,16")
    p.add_argument("--baseline-ramp", default="1,2,3,4,6")
    p.add_argument("--paper-ramp", default="1,2")
    p.add_argument("--paper", default="vldrive-tinyllama,vldrive-llama-star",
                   help="paper presets timed in-process (empty: none)")
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--warmup", type=float, default=2.0)
    p.add_argument("--points", type=int, default=20000)
    p.add_argument("--server-env", default="", help="KEY=VALUE,... for every server")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "capacity"))
    p.add_argument("--recount-flops", action="store_true",
                   help="re-count the GFLOP of an existing OUT.json and rewrite OUT.md")
    a = p.parse_args(argv)
    if a.recount_flops:
        return recount(Path(a.out))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    logdir = out.parent / "capacity-logs"
    logdir.mkdir(exist_ok=True)
    env = dict(kv.split("=", 1) for kv in a.server_env.split(",") if kv)
    log = lambda s: print(s, flush=True)  # noqa: E731
    import torch
    res = {"meta": {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([".venv/bin/python", "bench/capacity.py", *(argv or sys.argv[1:])]),
        "machine": f"{platform.machine()}, torch {torch.__version__}, Python "
                   f"{platform.python_version()}",
        "cores": os.cpu_count(), "duration_s": a.duration, "warmup_s": a.warmup,
        "points": a.points}}
    log("machine peaks ...")
    res["peaks"] = machine_peaks()
    log(f"  fp32 {res['peaks']['fp32_gflops']:.0f}  bf16 {res['peaks']['bf16_gflops']:.0f} GFLOP/s")
    from vldrive.config import default_checkpoint
    ckpt = default_checkpoint()
    gf = {dt: gflop_per_frame(ckpt, dt) for dt in ("fp32", "bf16")}
    res["gflop"] = gf
    log(f"  GFLOP/frame: {gf['fp32']}")
    res["paper"] = []
    for preset in [x for x in a.paper.split(",") if x]:
        log(f"in-process {preset} bf16 ...")
        res["paper"].append(paper_preset_latency(preset, "bf16"))
        gf[preset] = res["paper"][-1]["gflop"]
        log(f"  {res['paper'][-1]}")
    torch.set_num_threads(1)         # the client process stays light while servers run
    res["servers"] = []
    for name in [c for c in a.configs.split(",") if c]:
        cfg = CONFIGS[name]()
        cfg.env.update(env)
        cfg.ramp = [int(x) for x in (a.paper_ramp if "tinyllama" in name else
                                     a.baseline_ramp if "max-batch-1" in name else
                                     a.ramp).split(",")]
        log(f"server {name} ...")
        r = ramp_server(cfg, logdir, a.duration, a.warmup, a.points, log)
        r["gflop"] = gf.get("vldrive-tinyllama" if "tinyllama" in name else
                            "bf16" if "bf16" in name else "fp32", {})
        res["servers"].append(r)
        log(f"  capacity {r['capacity']}")
        Path(str(out) + ".json").write_text(json.dumps(res, indent=1))
    Path(str(out) + ".json").write_text(json.dumps(res, indent=1))
    Path(str(out) + ".md").write_text(markdown(res))
    log(f"wrote {out}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
