#!/usr/bin/env python
"""Serving benchmark of the VLDrive policy server (`vldrive serve`) on vldrive-small.

What is measured:

1. In-process ceiling (a child process, so no torch threads linger in the client process):
   `model.encode` + `model.step` on pre-decoded inputs at batch 1, 8, 32 (torch threads 2),
   per dtype; `SensorCodec.decode` time per JPEG frame; the server-side parse cost of one
   request body (JSON + pydantic + base64, protobuf + wire conversion).
2. The real server as a subprocess per configuration (batching on: --max-batch 32
   --max-wait-ms 5; off: --max-batch 1 --max-wait-ms 0; optional bf16 batching-on), with
   closed-loop clients, one thread per session (REST-JSON, REST-protobuf, gRPC unary Step,
   optionally the gRPC Drive stream), 1 / 8 / 32 concurrent sessions. Per cell: fresh sessions,
   warm-up, then a fixed measurement window; steps/s = answers completed in the window / window;
   latency = client-side round trip; server `timings` (queue_ms, model_ms, total_ms) and
   `batch_size` from each answer; CPU time used by the client process and by the server
   process during the window.

outside-model share = (client latency − server model_ms − server queue_ms) / client latency,
median over requests: transport (serialisation, HTTP / gRPC, parsing) + sensor decode +
client overhead. It is split into decode ≈ total_ms − queue_ms − model_ms (engine receipt to
enqueue, mostly `SensorCodec.decode`) and transport ≈ latency − total_ms.

Usage:  .venv/bin/python bench/serve.py [--window 6] [--warmup 1.5] [--no-bf16] [--no-drive]
Writes bench/results/serve.md and bench/results/serve.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import resource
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import terminate  # noqa: E402

PRESET = "vldrive-small"
INSTRUCTION = "Turn left at the next intersection."
N_FRAMES = 8
LIDAR_POINTS = 20000


# ------------------------------------------------------------------------------ small helpers
def pct(xs, p: float) -> float:
    """Linear-interpolated percentile, p in [0, 1] (nan for no samples)."""
    return float(np.percentile(list(xs), 100 * p)) if len(xs) else float("nan")


def med(xs) -> float:
    return pct(xs, 0.5)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads), seconds."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return float("nan")


def self_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "?"


def fmt(x, nd=1):
    if x is None or (isinstance(x, float) and x != x):
        return "–"
    if isinstance(x, float):
        if abs(x) >= 100:
            return f"{x:.0f}"
        return f"{x:.{nd}f}"
    return str(x)


# ------------------------------------------------------------------------------ payloads
def make_arrays(spec: dict, t: int):
    """Smooth random camera images (low-frequency field + texture, like vldrive/synthetic.py)
    at the native sizes, and LIDAR_POINTS points uniform in the BEV range."""
    from PIL import Image
    rng = np.random.default_rng(7000 + t)
    cams = {}
    for view, c in spec["cameras"].items():
        w, h = int(c["width"]), int(c["height"])
        low = rng.random((max(h // 16, 1), max(w // 16, 1), 3))
        low_img = Image.fromarray((low * 255).astype(np.uint8)).resize((w, h),
                                                                        Image.Resampling.BILINEAR)
        u = 0.7 * (np.asarray(low_img, dtype=np.float32) / 255.0) + 0.3 * rng.random((h, w, 3))
        cams[view] = np.clip(u * 255.0, 0, 255).astype(np.uint8)
    lid = spec["lidar"]
    x0, x1 = lid["x_range"]
    y0, y1 = lid["y_range"]
    p = rng.random((LIDAR_POINTS, 4))
    pts = np.stack([x0 + (x1 - x0) * p[:, 0], y0 + (y1 - y0) * p[:, 1],
                    -2.5 + 3.5 * p[:, 2], p[:, 3]], axis=1).astype(np.float32)
    return cams, pts


def make_frames(spec: dict) -> list[dict]:
    """→ [{"cameras": {view: jpeg bytes}, "lidar": bytes}] × N_FRAMES."""
    from sim.client import encode_image, lidar_bytes
    out = []
    for t in range(N_FRAMES):
        cams, pts = make_arrays(spec, t)
        out.append({"cameras": {v: encode_image(a, quality=90) for v, a in cams.items()},
                    "lidar": lidar_bytes(pts)})
    return out


def frame_input(fr: dict, speed: float = 3.0):
    from vldrive.sensors import FrameInput, ImageInput
    return FrameInput(cameras={v: ImageInput(encoded=b) for v, b in fr["cameras"].items()},
                      lidar=fr["lidar"], speed=speed)


# ------------------------------------------------------------------------------ model-only child
def model_only(out_path: str, dtypes: list[str], spec_json: str) -> None:
    """Runs in a child process: in-process ceiling, decode and parse costs."""
    import torch

    from service import messages
    from vldrive.sensors import SensorCodec
    from wire import jsonmap
    from vldrive.checkpoint import parse_dtype
    from vldrive.config import VLDriveConfig
    from vldrive.model import VLDrive
    from vldrive.tokenizer import default_tokenizer
    from wire.v1 import policy_pb2 as pb

    torch.set_num_threads(2)
    spec = json.loads(spec_json)
    frames = make_frames(spec)
    cfg = VLDriveConfig.from_name(PRESET)
    codec = SensorCodec(cfg)
    res: dict = {"torch_threads": torch.get_num_threads()}

    # decode per frame (one thread, as in a server request thread)
    fins = [frame_input(f) for f in frames]
    for i in range(3):
        codec.decode(fins[i % N_FRAMES], seed=i)
    ts = []
    for i in range(60):
        t0 = time.perf_counter()
        codec.decode(fins[i % N_FRAMES], seed=i)
        ts.append((time.perf_counter() - t0) * 1e3)
    res["decode_ms"] = {"p50": med(ts), "p90": pct(ts, 0.9), "n": len(ts)}
    res["payload_bytes"] = {
        "jpeg_front": int(np.mean([len(f["cameras"]["front"]) for f in frames])),
        "jpeg_side": int(np.mean([len(f["cameras"]["left"]) for f in frames])),
        "lidar": len(frames[0]["lidar"]),
    }
    # the bodies the SDK sends (as the serving cells below do)
    from sim.client import patch_step_json
    pbytes = _bodies(frames, "x" * 32, "proto")
    jbytes = [patch_step_json(b, i) for i, b in enumerate(_bodies(frames, "", "json"))]
    res["payload_bytes"]["body_proto"] = int(np.mean([len(b) for b in pbytes]))
    res["payload_bytes"]["body_json"] = int(np.mean([len(b) for b in jbytes]))

    def parse_json(b):
        return messages.step_input(jsonmap.parse(b, pb.StepRequest))

    def parse_proto(b):
        m = pb.StepRequest()
        m.ParseFromString(b)
        return messages.step_input(m)

    for name, fn, bodies in (("parse_json_ms", parse_json, jbytes),
                             ("parse_proto_ms", parse_proto, pbytes)):
        ts = []
        for i in range(40):
            t0 = time.perf_counter()
            fn(bodies[i % N_FRAMES])
            ts.append((time.perf_counter() - t0) * 1e3)
        res[name] = {"p50": med(ts[3:]), "n": len(ts) - 3}

    decoded = [codec.decode(fins[i], seed=i) for i in range(N_FRAMES)]
    tok = default_tokenizer()
    ids = tok.encode(INSTRUCTION)
    res["model"] = {}
    for dt in dtypes:
        torch.manual_seed(0)
        model = VLDrive(cfg).to(parse_dtype(dt)).eval()
        rows = {}
        for B in (1, 8, 32):
            n_steps = {1: 24, 8: 10, 32: 7}[B]
            with torch.inference_mode():
                states = []
                for _ in range(B):
                    st = model.new_state()
                    model.set_instruction(st, ids)
                    states.append(st)
                enc, step = [], []
                for k in range(n_steps):
                    x = codec.collate([decoded[(k + b) % N_FRAMES] for b in range(B)])
                    t0 = time.perf_counter()
                    feats = model.encode(x)
                    t1 = time.perf_counter()
                    model.step(states, feats)
                    t2 = time.perf_counter()
                    enc.append((t1 - t0) * 1e3)
                    step.append((t2 - t1) * 1e3)
            e, s = med(enc[2:]), med(step[2:])
            rows[str(B)] = {"encode_ms": e, "step_ms": s, "total_ms": e + s,
                            "steps_per_s": B / ((e + s) / 1e3), "n": n_steps - 2,
                            "frames_seen_end": states[0].frames_seen}
            print(f"  model-only {dt} B={B}: encode {e:.1f} ms, step {s:.1f} ms, "
                  f"{rows[str(B)]['steps_per_s']:.1f} steps/s", flush=True)
        res["model"][dt] = rows
        del model
    Path(out_path).write_text(json.dumps(res))


# ------------------------------------------------------------------------------ server process
class Server:
    def __init__(self, name: str, max_batch: int, max_wait_ms: float, dtype: str, logdir: str):
        self.name = name
        self.http_port, self.grpc_port = free_port(), free_port()
        self.args = [sys.executable, "-m", "apps.cli", "serve", "--preset", PRESET,
                     "--threads", "2", "--http-port", str(self.http_port),
                     "--grpc-port", str(self.grpc_port), "--max-batch", str(max_batch),
                     "--max-wait-ms", str(max_wait_ms), "--queue-size", "4096",
                     "--deadline-ms", "600000", "--max-sessions", "1000",
                     "--log-level", "warning", "--dtype", dtype]
        self.log_path = os.path.join(logdir, f"server-{name}.log")
        self.proc: subprocess.Popen | None = None
        self.base = f"http://127.0.0.1:{self.http_port}"
        self.startup_s = float("nan")
        self.exit_code = None
        self.stop_s = float("nan")

    def start(self, timeout: float = 120.0) -> None:
        from sim.client import Client
        self._log = open(self.log_path, "wb")
        t0 = time.monotonic()
        self.proc = subprocess.Popen(self.args, cwd=ROOT, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        with Client(self.base, timeout=2.0) as c:
            while time.monotonic() - t0 < timeout:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"server {self.name} exited with {self.proc.returncode}: "
                                       f"{self.log_tail()}")
                if c.ready():                       # GET /readyz is 200
                    self.startup_s = time.monotonic() - t0
                    return
                time.sleep(0.2)
        raise RuntimeError(f"server {self.name} not ready after {timeout:.0f} s")

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            t0 = time.monotonic()
            terminate(self.proc)
            self.stop_s = time.monotonic() - t0
        self.exit_code = self.proc.returncode
        self._log.close()

    def log_tail(self, n: int = 4000) -> str:
        try:
            return Path(self.log_path).read_text(errors="replace")[-n:]
        except OSError:
            return ""


# ------------------------------------------------------------------------------ client cells
class Recorder:
    def __init__(self):
        self.lock = threading.Lock()
        self.rows = []            # (t_end, latency_ms, queue_ms, model_ms, total_ms, batch)
        self.errors: dict[str, int] = {}
        self.error_samples: list[str] = []

    def ok(self, t_end, lat, q, m, tot, b):
        self.rows.append((t_end, lat, q, m, tot, b))       # list.append is atomic

    def err(self, key: str, detail: str):
        with self.lock:
            self.errors[key] = self.errors.get(key, 0) + 1
            if len(self.error_samples) < 5:
                self.error_samples.append(f"{key}: {detail[:300]}")


def _bodies(frames: list[dict], session_id: str, kind: str) -> list[bytes]:
    """One step body per frame, built once with the SDK (`encode_step_proto` /
    `encode_step_json`); each step re-targets it to its frame index (`patch_step_*`)."""
    from sim.client import Frame, encode_step_json, encode_step_proto
    fr = [Frame(cameras=dict(f["cameras"]), lidar=f["lidar"], speed=3.0) for f in frames]
    if kind == "json":
        return [encode_step_json(0, f) for f in fr]
    return [encode_step_proto(session_id, 0, f) for f in fr]


def _step_error(rec: Recorder, e, transport: str) -> None:
    """Count a failed step under its HTTP status (REST) or its code (gRPC, Drive; REST
    connection errors under the SDK's class name) and pause a little after a transport
    error, so that a dead server does not spin the client."""
    from sim.client import TransportError
    if e.http_status is not None:
        rec.err(f"HTTP {e.http_status}", str(e))
        return
    rec.err(type(e).__name__ if transport == "rest" and isinstance(e, TransportError)
            else f"{transport} {e.code}", str(e))
    time.sleep(0.05)


def _closed_loop(send, bodies, patch, stop, rec, on_error) -> None:
    """One session, closed loop until `stop`: frame t's body (`patch(body, t)`), sent with
    `send` (an SDK call → StepResult), answered, recorded; then frame t + 1. A typed error
    goes to `on_error`, which returns True when the session cannot go on."""
    from sim.client import VLDriveError
    t = 0
    while not stop.is_set():
        body = patch(bodies[t % N_FRAMES], t)
        t0 = time.perf_counter()
        try:
            r = send(body)
        except VLDriveError as e:
            t += 1
            if on_error(e):
                return
            continue
        t1 = time.perf_counter()
        t += 1
        rec.ok(t1, (t1 - t0) * 1e3, r.queue_ms, r.model_ms, r.total_ms, r.batch_size)


def _patch_proto(body: bytes, t: int) -> bytes:
    from sim.client import patch_step_proto
    return patch_step_proto(body, frame_index=t)


def client_rest(base, sid, frames, proto, stop, rec):
    from sim.client import JSON, PROTO, Client, patch_step_json
    kind = "proto" if proto else "json"
    with Client(base, "rest", timeout=600.0, body=kind, max_connections=1) as c:
        ctype = PROTO if proto else JSON
        _closed_loop(lambda b: c.step_raw(sid, b, ctype), _bodies(frames, sid, kind),
                     _patch_proto if proto else patch_step_json, stop, rec,
                     lambda e: _step_error(rec, e, "rest"))


def client_grpc(client, sid, frames, stop, rec):
    _closed_loop(client.step_msg, _bodies(frames, sid, "proto"), _patch_proto, stop, rec,
                 lambda e: _step_error(rec, e, "gRPC"))


def client_drive(client, sid, frames, stop, rec):
    with client.drive(sid) as stream:
        def on_error(e) -> bool:
            if stream.failed is not None:          # the stream is over
                _step_error(rec, e, "gRPC")
                return True
            rec.err(f"Drive {e.code}", e.message)  # one frame refused; the stream goes on
            return False
        _closed_loop(stream.send_msg, _bodies(frames, sid, "proto"), _patch_proto, stop, rec,
                     on_error)


def run_cell(srv: Server, transport: str, sessions: int, frames: list[dict],
             warmup_s: float, window_s: float) -> dict:
    from sim.client import Client, VLDriveError

    control = Client(srv.base, timeout=60.0)
    sids = [control.create_session(INSTRUCTION).session_id for _ in range(sessions)]
    rec = Recorder()
    stop = threading.Event()
    shared = None                 # gRPC: one SDK client (one channel) for every thread
    threads = []
    for sid in sids:
        if transport in ("rest-json", "rest-proto"):
            target, args = client_rest, (srv.base, sid, frames, transport == "rest-proto",
                                         stop, rec)
        else:
            if shared is None:
                shared = Client(f"127.0.0.1:{srv.grpc_port}", "grpc", timeout=600.0)
                if not shared.ready():
                    raise RuntimeError(f"server {srv.name}: gRPC not serving")
            target = client_grpc if transport == "grpc" else client_drive
            args = (shared, sid, frames, stop, rec)
        threads.append(threading.Thread(target=target, args=args, daemon=True))
    t_start = time.perf_counter()
    for th in threads:
        th.start()
    time.sleep(warmup_s)
    ws = time.perf_counter()
    c0, s0 = self_cpu_s(), proc_cpu_s(srv.proc.pid)
    time.sleep(window_s)
    we = time.perf_counter()
    c1, s1 = self_cpu_s(), proc_cpu_s(srv.proc.pid)
    stop.set()
    for th in threads:
        th.join(120)
    hung = sum(th.is_alive() for th in threads)
    drain_s = time.perf_counter() - we
    # session state at the end of the cell, then close
    cached = []
    with control:
        for sid in sids:
            try:
                d = control.get_session(sid)
                cached.append((d.frames_seen, d.cached_frames))
                control.close_session(sid)
            except VLDriveError as e:
                rec.err("session-close", str(e))
    if shared is not None:
        shared.close()

    rows = [r for r in rec.rows if ws <= r[0] <= we]
    lat = [r[1] for r in rows]
    out = {"transport": transport, "sessions": sessions, "n": len(rows),
           "steps_per_s": len(rows) / (we - ws), "window_s": we - ws,
           "warmup_s": warmup_s, "all_answers": len(rec.rows),
           "errors": rec.errors, "error_samples": rec.error_samples, "hung_threads": hung,
           "drain_s": drain_s, "client_cpu_cores": (c1 - c0) / (we - ws),
           "server_cpu_cores": (s1 - s0) / (we - ws),
           "frames_seen_end_mean": statistics.mean(f for f, _ in cached) if cached else None,
           "cached_frames_end_mean": statistics.mean(c for _, c in cached) if cached else None}
    if rows:
        q = [r[2] for r in rows]
        m = [r[3] for r in rows]
        tot = [r[4] for r in rows]
        b = [r[5] for r in rows]
        out.update({
            "p50_ms": med(lat), "p90_ms": pct(lat, 0.9), "p99_ms": pct(lat, 0.99),
            "max_ms": max(lat), "mean_ms": statistics.mean(lat),
            "p99_over_p50": pct(lat, 0.99) / med(lat),
            "mean_batch": statistics.mean(b), "max_batch_seen": max(b),
            "model_ms_p50": med(m), "queue_ms_p50": med(q), "queue_ms_p99": pct(q, 0.99),
            "total_ms_p50": med(tot),
            "decode_ms_p50": med([t_ - q_ - m_ for t_, q_, m_ in zip(tot, q, m)]),
            "transport_ms_p50": med([l_ - t_ for l_, t_ in zip(lat, tot)]),
            "outside_ms_p50": med([l_ - q_ - m_ for l_, q_, m_ in zip(lat, q, m)]),
            "outside_share": med([(l_ - q_ - m_) / l_ for l_, q_, m_ in zip(lat, q, m)]),
            # the batch's model time per step it produced (what batching buys)
            "model_ms_per_step": med([m_ / b_ for m_, b_ in zip(m, b)]),
        })
    out["wall_s"] = time.perf_counter() - t_start
    return out


# ------------------------------------------------------------------------------ report
def table(cells: list[dict]) -> list[str]:
    lines = ["| config | transport | sessions | steps/s | p50 ms | p99 ms | p99/p50 | mean batch "
             "| model_ms p50 | queue_ms p50 | decode ms p50 | transport ms p50 | outside-model "
             "share | n | errors | client CPU cores | server CPU cores | frames/session |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:"
             "|---:|---:|"]
    for c in cells:
        err = sum(c["errors"].values()) if c.get("errors") else 0
        lines.append(
            f"| {c['config']} | {c['transport']} | {c['sessions']} | {fmt(c['steps_per_s'])} "
            f"| {fmt(c.get('p50_ms'))} | {fmt(c.get('p99_ms'))} | {fmt(c.get('p99_over_p50'), 2)} "
            f"| {fmt(c.get('mean_batch'))} | {fmt(c.get('model_ms_p50'))} "
            f"| {fmt(c.get('queue_ms_p50'))} | {fmt(c.get('decode_ms_p50'))} "
            f"| {fmt(c.get('transport_ms_p50'))} "
            f"| {fmt(100 * c['outside_share'], 1) + '%' if 'outside_share' in c else '–'} "
            f"| {c['n']} | {err} | {fmt(c['client_cpu_cores'], 2)} "
            f"| {fmt(c['server_cpu_cores'], 2)} | {fmt(c.get('frames_seen_end_mean'), 0)} |")
    return lines


def find(cells, config, transport, sessions):
    for c in cells:
        if c["config"] == config and c["transport"] == transport and c["sessions"] == sessions:
            return c
    return None


def summary(cells: list[dict], mo: dict) -> tuple[list[str], dict]:
    lines, data = [], {"speedup_32": {}, "p99_p50_32": {}, "outside_1": {}}
    lines.append("### Batching speedup at 32 sessions (target ≥ 4×: steps/s batching on ÷ "
                 "max-batch 1)")
    lines.append("")
    lines.append("| transport | on steps/s | off steps/s | speedup | target |")
    lines.append("|---|---:|---:|---:|---|")
    for tr in ("grpc", "rest-proto", "rest-json"):
        on, off = find(cells, "on-fp32", tr, 32), find(cells, "off-fp32", tr, 32)
        if on and off and off["steps_per_s"] > 0:
            sp = on["steps_per_s"] / off["steps_per_s"]
            data["speedup_32"][tr] = sp
            lines.append(f"| {tr} | {fmt(on['steps_per_s'])} | {fmt(off['steps_per_s'])} "
                         f"| {sp:.2f}× | {'met' if sp >= 4 else 'NOT met'} |")
    m = mo.get("model", {})
    if "fp32" in m:
        r1, r32 = m["fp32"]["1"], m["fp32"]["32"]
        lines.append(f"| *in-process model ceiling* | {fmt(r32['steps_per_s'])} (B=32) "
                     f"| {fmt(r1['steps_per_s'])} (B=1) "
                     f"| {r32['steps_per_s'] / r1['steps_per_s']:.2f}× | — |")
        data["model_ceiling_speedup_fp32"] = r32["steps_per_s"] / r1["steps_per_s"]
    lines += ["", "### p99 / p50 at 32 sessions with batching (target ≤ 2)", "",
              "| config | transport | p50 ms | p99 ms | p99/p50 | target |", "|---|---|---:|---:|---:|---|"]
    for c in cells:
        if c["sessions"] == 32 and c["config"].startswith("on") and "p99_over_p50" in c:
            r = c["p99_over_p50"]
            data["p99_p50_32"][f"{c['config']}/{c['transport']}"] = r
            lines.append(f"| {c['config']} | {c['transport']} | {fmt(c['p50_ms'])} "
                         f"| {fmt(c['p99_ms'])} | {r:.2f} | {'met' if r <= 2 else 'NOT met'} |")
    lines += ["", "### Outside-model share at 1 session (target ≤ 10% for gRPC and REST-protobuf)",
              "", "| config | transport | latency p50 ms | outside ms p50 (decode + transport) "
              "| share | target |", "|---|---|---:|---:|---:|---|"]
    for c in cells:
        if c["sessions"] == 1 and "outside_share" in c:
            s = c["outside_share"]
            data["outside_1"][f"{c['config']}/{c['transport']}"] = s
            tgt = ("met" if s <= 0.10 else "NOT met") if c["transport"] in (
                "grpc", "rest-proto", "grpc-drive") else "(no target)"
            lines.append(f"| {c['config']} | {c['transport']} | {fmt(c['p50_ms'])} "
                         f"| {fmt(c['outside_ms_p50'])} ({fmt(c['decode_ms_p50'])} + "
                         f"{fmt(c['transport_ms_p50'])}) | {100 * s:.1f}% | {tgt} |")
    return lines, data


def limits(cells: list[dict], mo: dict) -> list[str]:
    out = []
    m = mo.get("model", {})
    for dt, rows in m.items():
        r1, r32 = rows["1"], rows["32"]
        out.append(f"- in-process ceiling, {dt}: batch 32 gives {r32['steps_per_s']:.1f} steps/s vs "
                   f"{r1['steps_per_s']:.1f} at batch 1 ({r32['steps_per_s'] / r1['steps_per_s']:.2f}×); "
                   f"encoder {r1['encode_ms']:.1f} ms/sample at B=1 → {r32['encode_ms'] / 32:.1f} at B=32 "
                   f"({100 * r32['encode_ms'] / r32['total_ms']:.0f}% of the B=32 step)")
    if "fp32" in m and "bf16" in m:
        out.append(f"- best in-process ceiling vs fp32 batch 1: bf16 B=32 / fp32 B=1 = "
                   f"{m['bf16']['32']['steps_per_s'] / m['fp32']['1']['steps_per_s']:.2f}×")
    for c in cells:
        if c["sessions"] == 32 and c["config"].startswith("on") and c["dtype"] in m:
            ceil = m[c["dtype"]]["32"]["steps_per_s"]
            out.append(f"- {c['config']} {c['transport']} at 32 sessions: {c['steps_per_s']:.1f} steps/s "
                       f"= {100 * c['steps_per_s'] / ceil:.0f}% of the in-process B=32 ceiling "
                       f"({ceil:.1f}); mean batch {c.get('mean_batch', float('nan')):.1f}, queue_ms p50 "
                       f"{c.get('queue_ms_p50', float('nan')):.0f}, decode p50 "
                       f"{c.get('decode_ms_p50', float('nan')):.0f} ms, transport p50 "
                       f"{c.get('transport_ms_p50', float('nan')):.0f} ms")
    # server model time vs the same model in-process (per sample at the batch it ran)
    for c in cells:
        if c["sessions"] == 1 and c["transport"] == "grpc" and c["dtype"] in m and "model_ms_p50" in c:
            ref = m[c["dtype"]]["1"]["total_ms"]
            r = c["model_ms_p50"] / ref
            flag = "  **← server model step much slower than in-process**" if r > 1.5 else ""
            out.append(f"- {c['config']} 1 session: server model_ms p50 {c['model_ms_p50']:.1f} vs "
                       f"in-process {ref:.1f} ms ({r:.2f}×), server CPU {c['server_cpu_cores']:.2f} "
                       f"cores{flag}")
    cc = [c["client_cpu_cores"] for c in cells]
    sc = [c["server_cpu_cores"] for c in cells]
    out.append(f"- client process CPU: {min(cc):.2f}–{max(cc):.2f} cores over the cells; server "
               f"process {min(sc):.2f}–{max(sc):.2f} cores (of {os.cpu_count()})")
    if "fp32" in m:
        d = mo["decode_ms"]["p50"]
        out.append(f"- decode alone {d:.1f} ms/frame = {100 * d / (d + m['fp32']['1']['total_ms']):.0f}% of "
                   f"(decode + in-process fp32 B=1 step); protobuf parse "
                   f"{mo['parse_proto_ms']['p50']:.2f} ms, JSON parse {mo['parse_json_ms']['p50']:.2f} ms")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--window", type=float, default=6.0, help="measurement window per cell, s")
    ap.add_argument("--warmup", type=float, default=1.5, help="warm-up per cell, s")
    ap.add_argument("--no-bf16", action="store_true", help="skip the bf16 batching-on rows")
    ap.add_argument("--no-drive", action="store_true", help="skip the gRPC Drive-stream rows")
    ap.add_argument("--no-json-off", action="store_true", help="skip REST-JSON with batching off")
    ap.add_argument("--sessions", default="1,8,32")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--_model-only", dest="model_only", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.model_only:
        model_only(args.model_only[0], args.model_only[1].split(","), args.model_only[2])
        return 0

    import grpc
    import httpx
    import torch  # version only; the client process never runs torch ops

    from sim.client import Client
    from vldrive.config import VLDriveConfig, sensor_spec

    T0 = time.perf_counter()
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    load_start = loadavg()
    sessions_list = [int(s) for s in args.sessions.split(",")]
    dtypes = ["fp32"] if args.no_bf16 else ["fp32", "bf16"]
    logdir = tempfile.mkdtemp(prefix="vldrive-bench-serve-")

    # sensor spec as the server publishes it (checked against GET /v1/model below)
    spec = sensor_spec(VLDriveConfig.from_name(PRESET))

    print(f"[{time.perf_counter() - T0:5.1f}s] model-only ceiling, decode, parse "
          f"(child process) ...", flush=True)
    mo_path = os.path.join(logdir, "model_only.json")
    subprocess.run([sys.executable, __file__, "--_model-only", mo_path, ",".join(dtypes),
                    json.dumps(spec)], cwd=ROOT, check=True, timeout=400)
    mo = json.loads(Path(mo_path).read_text())
    print(f"  decode {mo['decode_ms']['p50']:.2f} ms/frame; parse json "
          f"{mo['parse_json_ms']['p50']:.2f} ms, proto {mo['parse_proto_ms']['p50']:.2f} ms; "
          f"payload {mo['payload_bytes']}", flush=True)

    configs = [("on-fp32", 32, 5, "fp32",
                ["grpc", "rest-proto", "rest-json"] + ([] if args.no_drive else ["grpc-drive"])),
               ("off-fp32", 1, 0, "fp32",
                ["grpc", "rest-proto"] + ([] if args.no_json_off else ["rest-json"]))]
    if not args.no_bf16:
        configs.append(("on-bf16", 32, 5, "bf16", ["grpc"]))

    frames = None
    cells, servers = [], []
    model_info = None
    try:
        for name, mb, mw, dt, transports in configs:
            srv = Server(name, mb, mw, dt, logdir)
            servers.append(srv)
            print(f"[{time.perf_counter() - T0:5.1f}s] server {name}: {' '.join(srv.args[2:])}",
                  flush=True)
            srv.start()
            with Client(srv.base, timeout=10.0) as c:
                info = dataclasses.asdict(c.model_info())
            if model_info is None:
                model_info = info
                spec = info["sensor_spec"]
                frames = make_frames(spec)
            print(f"  ready in {srv.startup_s:.1f} s (dtype {info['dtype']}, max_batch "
                  f"{info['limits']['max_batch']})", flush=True)
            for tr in transports:
                for n in sessions_list:
                    c = run_cell(srv, tr, n, frames, args.warmup, args.window)
                    c.update(config=name, max_batch=mb, max_wait_ms=mw, dtype=dt)
                    cells.append(c)
                    print(f"  {name:8s} {tr:10s} {n:3d} sess: {c['steps_per_s']:6.1f} steps/s  "
                          f"p50 {fmt(c.get('p50_ms')):>6} p99 {fmt(c.get('p99_ms')):>6} ms  "
                          f"batch {fmt(c.get('mean_batch'))}  model {fmt(c.get('model_ms_p50'))}"
                          f"  queue {fmt(c.get('queue_ms_p50'))}  outside "
                          f"{fmt(100 * c.get('outside_share', float('nan')))}%  "
                          f"cpu client {c['client_cpu_cores']:.2f} server "
                          f"{c['server_cpu_cores']:.2f}  err {sum(c['errors'].values())}",
                          flush=True)
                    if srv.proc.poll() is not None:
                        raise RuntimeError(f"server {name} died: {srv.log_tail()}")
            srv.stop()
            print(f"  stopped: exit {srv.exit_code} after {srv.stop_s:.1f} s", flush=True)
    finally:
        for srv in servers:
            try:
                srv.stop()
            except Exception as e:  # noqa: BLE001
                print(f"warning: stopping {srv.name}: {e}", file=sys.stderr)

    total_s = time.perf_counter() - T0
    server_logs = {s.name: s.log_tail(3000) for s in servers}
    sum_lines, sum_data = summary(cells, mo)

    cmd = " ".join([".venv/bin/python", "bench/serve.py"] + sys.argv[1:])
    md = ["# VLDrive policy server benchmark (vldrive-small, CPU)", "",
          f"- date: {started}", f"- command: `{cmd}`",
          f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"torch {torch.__version__}, httpx {httpx.__version__}, grpcio {grpc.__version__}, "
          f"Python {platform.python_version()}",
          f"- load average at start / end: {load_start} / {loadavg()}",
          f"- preset {PRESET}, server dtypes: {', '.join(sorted({c[3] for c in configs}))}; "
          f"random weights (seed 0); server `--threads 2 --queue-size 4096 --deadline-ms 600000 "
          f"--max-sessions 1000`; batching on = `--max-batch 32 --max-wait-ms 5`, "
          f"off = `--max-batch 1 --max-wait-ms 0`",
          f"- payload per step: 4 JPEG q90 views at native size (front "
          f"{spec['cameras']['front']['width']}×{spec['cameras']['front']['height']} ≈ "
          f"{mo['payload_bytes']['jpeg_front'] / 1e3:.0f} kB, sides "
          f"{spec['cameras']['left']['width']}×{spec['cameras']['left']['height']} ≈ "
          f"{mo['payload_bytes']['jpeg_side'] / 1e3:.0f} kB each), LiDAR {LIDAR_POINTS} points "
          f"({mo['payload_bytes']['lidar'] / 1e3:.0f} kB); body protobuf "
          f"{mo['payload_bytes']['body_proto'] / 1e3:.0f} kB, JSON "
          f"{mo['payload_bytes']['body_json'] / 1e3:.0f} kB; {N_FRAMES} pre-built frames cycled",
          f"- per cell: fresh sessions (instruction set), {args.warmup:g} s warm-up, "
          f"{args.window:g} s window; closed loop, one client thread per session, all through "
          f"the SDK (REST: one sim.client.Client each; gRPC: one shared Client, one channel); "
          f"client and server on the same {os.cpu_count()} cores",
          f"- total runtime: {total_s:.0f} s", "",
          "## Serving cells", "", *table(cells), "",
          "steps/s = answers completed in the window ÷ window. Latency = client round trip. "
          "model_ms / queue_ms / total_ms are the server's `timings` (model_ms is the whole "
          "batch's time, shared by the steps in it; queue_ms includes the batch-fill wait). "
          "decode = total − queue − model (engine receipt → enqueue: sensor decode); transport = "
          "latency − total (client serialisation, HTTP/gRPC, server body parsing, answer "
          "encoding). outside-model share = median of (latency − model − queue) / latency. "
          "CPU cores = CPU seconds ÷ window of the client process (all its threads) and of the "
          "server process. frames/session = frames a session had stepped at the end of the cell "
          "(the LM cache grows up to 39 frames: later steps of long cells cost more).", "",
          "## Summary vs targets", "", *sum_lines, "",
          "## In-process ceiling (encode + model.step on pre-decoded inputs, torch threads 2)", "",
          "| dtype | batch | encode ms | step ms | total ms | steps/s | ms per sample |",
          "|---|---:|---:|---:|---:|---:|---:|"]
    for dt, rows in mo["model"].items():
        for B, r in rows.items():
            md.append(f"| {dt} | {B} | {fmt(r['encode_ms'])} | {fmt(r['step_ms'])} "
                      f"| {fmt(r['total_ms'])} | {fmt(r['steps_per_s'])} "
                      f"| {fmt(r['total_ms'] / int(B))} |")
    md += ["", f"Sessions start fresh; medians over {mo['model']['fp32']['1']['n']} / "
               f"{mo['model']['fp32']['8']['n']} / {mo['model']['fp32']['32']['n']} steps after 2 "
               "warm-up steps (short LM caches, like the serving cells).", "",
           "## Decode and parse (one thread, in-process)", "",
           f"- `SensorCodec.decode` of one JPEG frame (4 views + 20k points): "
           f"p50 {mo['decode_ms']['p50']:.2f} ms, p90 {mo['decode_ms']['p90']:.2f} ms",
           f"- JSON body → `StepInput` (json.loads + checks + json_format + base64): "
           f"p50 {mo['parse_json_ms']['p50']:.2f} ms",
           f"- protobuf body → `StepInput` (ParseFromString + messages.step_input): "
           f"p50 {mo['parse_proto_ms']['p50']:.2f} ms", ""]
    md += ["## What limits it (computed from this run)", "", *limits(cells, mo), ""]
    errs = [(c["config"], c["transport"], c["sessions"], c["errors"], c["error_samples"])
            for c in cells if c["errors"]]
    md += ["## Errors and server exits", ""]
    md += [f"- {a} {b} {n}: {e} {s}" for a, b, n, e, s in errs] or ["- no request errors"]
    md += [f"- server {s.name}: ready in {s.startup_s:.1f} s, SIGTERM → exit {s.exit_code} "
           f"in {s.stop_s:.1f} s" for s in servers]

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "serve.md").write_text("\n".join(md) + "\n")
    (out / "serve.json").write_text(json.dumps({
        "date": started, "command": cmd, "torch": torch.__version__, "preset": PRESET,
        "dtypes": sorted({c[3] for c in configs}), "total_s": total_s,
        "window_s": args.window, "warmup_s": args.warmup, "cpu_count": os.cpu_count(),
        "load_start": load_start, "load_end": loadavg(),
        "servers": [{"name": s.name, "args": s.args[1:], "startup_s": s.startup_s,
                     "exit_code": s.exit_code, "stop_s": s.stop_s} for s in servers],
        "model_info": model_info, "model_only": mo, "cells": cells, "summary": sum_data,
        "server_log_tails": server_logs}, indent=1, default=str))
    print()
    print("\n".join(table(cells)))
    print()
    print("\n".join(sum_lines))
    print(f"\ntotal runtime {total_s:.0f} s; wrote {out / 'serve.md'} and {out / 'serve.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
